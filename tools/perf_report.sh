#!/usr/bin/env bash
# Every benchmark behind docs/PERFORMANCE.md's table, one after another on this commit, each one's output in
# OUT (default runs/perf): `bash tools/perf_report.sh [OUT]`. Run it alone on the machine: the figures are
# ratios measured side by side within each tool, the absolute times only context.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/perf}
PY=.venv/bin/python
mkdir -p "$OUT"
git rev-parse --short HEAD > "$OUT/commit.txt"
{ nproc; grep -m1 "model name" /proc/cpuinfo; } > "$OUT/machine.txt"
run() { local name=$1; shift; echo "== $name: $*"; "$@" > "$OUT/$name.txt" 2>&1; tail -n 25 "$OUT/$name.txt"; }
run bench_serve $PY tools/bench_serve.py --json "$OUT/bench_serve.json"
run model_cost $PY tools/model_cost.py --json "$OUT/model_cost.json"
run bench_latency $PY tools/bench_latency.py --runs 100 --json "$OUT/bench_latency.json"
run bench_interfaces $PY tools/bench_interfaces.py --json "$OUT/bench_interfaces.json"
run bench_lanes $PY tools/bench_lanes.py
run bench_loading_ngsim $PY tools/bench_loading.py
run bench_loading_interaction $PY tools/bench_loading.py --data interaction:../shared/data/interaction --load-only
run bench_maps $PY tools/bench_maps.py
run bench_cli $PY tools/bench_cli.py
