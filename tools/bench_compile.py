"""Cold compile of the numba kernels: the CPU a fresh process spends importing serve's path with an empty
numba cache (a fresh install's first start, a fresh CI clone), beside the same import with that cache warm.

    .venv/bin/python tools/bench_compile.py [REV ...] [--runs 3] [--modules] [--json FILE]

Each REV (default: this working tree; `.` names it among commits) is unpacked with `git archive` as
tools/ab_compare.py does; runs alternate between the trees so that the machine's load hits each alike.
A run: one process imports `SERVE_PATH` with `NUMBA_CACHE_DIR` an empty folder (cold), then a second
process with the same folder (warm); `compile_s` = cold - warm, the kernels' compile alone. `--modules`:
the same for each `edge_pred.kernels` module in a process of its own (their sum counts twice what they
share). Prints per tree the median (min to max) over the runs, in CPU seconds (user + system).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ab_compare import REPO, unpack  # noqa: E402

SERVE_PATH = ("edge_pred.runtime.pipeline.stages", "edge_pred.runtime.json_codec")
KERNEL_MODULES = ("agents", "cdr", "kalman", "lanes", "map_frame", "modes", "paths", "tracks")
PROBE = ("import importlib, resource, sys\n"
         "for name in sys.argv[1:]:\n"
         "    importlib.import_module(name)\n"
         "usage = resource.getrusage(resource.RUSAGE_SELF)\n"
         "print(usage.ru_utime + usage.ru_stime)")


def import_cpu_s(tree: Path, modules: tuple[str, ...], cache: Path) -> float:
    """CPU seconds of a fresh process that imports modules from tree, numba's cache in `cache`."""
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-c", PROBE, *modules], cwd=tree, env=env, capture_output=True, text=True,
                          check=True)
    return float(done.stdout.strip())


def cold_and_warm(tree: Path, modules: tuple[str, ...]) -> dict[str, float]:
    """The import's CPU with an empty cache, then with the cache that run left, and their difference."""
    with tempfile.TemporaryDirectory(prefix="numba_cache_") as cache:
        cold = round(import_cpu_s(tree, modules, Path(cache)), 2)
        warm = round(import_cpu_s(tree, modules, Path(cache)), 2)
    return {"cold_s": cold, "warm_s": warm, "compile_s": round(cold - warm, 2)}


def targets(per_module: bool) -> dict[str, tuple[str, ...]]:
    """Name -> the modules one process imports: serve's path, and with per_module each kernels module."""
    named = {"serve_path": SERVE_PATH}
    if per_module:
        named |= {m: (f"edge_pred.kernels.{m}",) for m in KERNEL_MODULES}
    return named


def median_row(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f} to {max(values):.1f})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revs", nargs="*", default=["."], help="commits to compare (`.`: this working tree)")
    parser.add_argument("--runs", type=int, default=3, help="runs per tree (default 3)")
    parser.add_argument("--modules", action="store_true", help="also each kernels module in a process of its own")
    parser.add_argument("--json", type=Path, help="write the runs and medians here")
    args = parser.parse_args()
    results: dict[str, dict[str, list[dict]]] = {rev: {} for rev in args.revs}
    with tempfile.TemporaryDirectory(prefix="bench_compile_") as tmp:
        trees = {rev: REPO if rev == "." else unpack(rev, Path(tmp) / f"tree{i}") for i, rev in enumerate(args.revs)}
        for run in range(args.runs):
            for rev, tree in trees.items():
                print(f"run {run + 1} {rev}, load average {os.getloadavg()[0]:.2f}", flush=True)
                for name, modules in targets(args.modules).items():
                    results[rev].setdefault(name, []).append(cold_and_warm(tree, modules))
    print("CPU s, median (min to max): cold import / warm import / compile = cold - warm")
    medians: dict[str, dict[str, dict[str, float]]] = {}
    for rev, named in results.items():
        for name, runs in named.items():
            cells = [median_row([r[key] for r in runs]) for key in ("cold_s", "warm_s", "compile_s")]
            print(f"{rev} {name}: " + " / ".join(cells))
            medians.setdefault(rev, {})[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    if args.json:
        args.json.write_text(json.dumps({"runs": results, "median": medians, "load_average_end": os.getloadavg()[0]},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
