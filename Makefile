# Two entry points: `make demo` (the main job) and `make test` (the suite). Both create .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DATA ?= ../shared/data/commonroad-ngsim

.PHONY: demo test install

$(BIN)/edge-pred: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[train,dev]'
	touch $(BIN)/edge-pred

install: $(BIN)/edge-pred

demo: install
	$(BIN)/edge-pred eval --data commonroad:$(DATA) --split val --predictor lane-follow

test: install
	$(BIN)/python -m pytest
