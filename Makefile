# Two entry points: `make demo` (the main job) and `make test` (the suite). The suite's .venv has the train
# and dev extras (torch); the demo's .venv-demo only what the demo needs: the vehicle install and the plots.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO_BIN := .venv-demo/bin
DATA ?= ../shared/data/commonroad-ngsim

.PHONY: demo test install

# constraints.txt: the exact versions of what the runtime's results depend on (numpy, numba, orjson, ...)
$(BIN)/edge-pred: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -c constraints.txt -e '.[train,dev]'
	touch $(BIN)/edge-pred

install: $(BIN)/edge-pred

$(DEMO_BIN)/edge-pred: pyproject.toml constraints.txt
	$(PYTHON) -m venv .venv-demo
	$(DEMO_BIN)/pip install -q -c constraints.txt -e '.[plots]'
	touch $(DEMO_BIN)/edge-pred

DEMO_LOGS := logs/demo
# sim (the synthetic demo scene, 15 s at 10 Hz) -> serve (embedded model, loopback zenoh) -> MCAP log,
# then replay of that log through the same pipeline, with a JSON report and plots in $(DEMO_LOGS).
demo: $(DEMO_BIN)/edge-pred
	rm -rf $(DEMO_LOGS)
	$(DEMO_BIN)/edge-pred serve --log-dir $(DEMO_LOGS) --duration 120 & serve=$$!; \
	$(DEMO_BIN)/edge-pred sim --wait-s 60; sim=$$?; sleep 1; kill -TERM $$serve; wait $$serve && test $$sim -eq 0
	$(DEMO_BIN)/edge-pred replay $(DEMO_LOGS)/serve-*.mcap --json $(DEMO_LOGS)/replay.json --plot $(DEMO_LOGS)/plots

test: install
	$(BIN)/python -m pytest
