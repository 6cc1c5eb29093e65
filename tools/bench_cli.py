"""Benchmark: `edge-pred --help`, the command line's start (goal: under 0.3 s, with no numba import).

Runs `python -m edge_pred.cli --help` --runs times, each in a fresh interpreter (bytecode already cached:
one untimed run first), and prints the wall time of each, their median and best, and which of the heavy
libraries the parser's import pulled in (none is the goal). Exit status 1 when the median is over --goal-s
or a heavy library was imported.

    .venv/bin/python tools/bench_cli.py [--runs 10] [--goal-s 0.3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "numba", "onnxruntime", "zenoh", "torch", "shapely", "pyarrow")


def help_seconds() -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "edge_pred.cli", "--help"], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def heavy_imports() -> list[str]:
    script = ("import sys; from edge_pred.cli import build_parser; build_parser(); "
              f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, check=True, capture_output=True, text=True).stdout
    return [m for m in out.strip().split(",") if m]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--goal-s", type=float, default=0.3)
    args = parser.parse_args()
    help_seconds()  # compiles the bytecode
    runs = [help_seconds() for _ in range(args.runs)]
    heavy = heavy_imports()
    median = statistics.median(runs)
    print("runs (s):", " ".join(f"{s:.3f}" for s in runs))
    print(f"edge-pred --help: median {median:.3f} s, best {min(runs):.3f} s (goal {args.goal_s} s); "
          f"heavy libraries imported: {', '.join(heavy) or 'none'}")
    return 0 if median <= args.goal_s and not heavy else 1


if __name__ == "__main__":
    sys.exit(main())
