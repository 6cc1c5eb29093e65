"""Machine stall probe: the same small piece of CPU work every 10 ms, and every run of it that took over
--factor times the median, with its thread CPU time.

A stall that also hits this process, which shares nothing with serve, is the machine's (the host, the
hypervisor, the kernel), not serve's: compare its times with the late frames of `tools/soak.py`. The work
runs on one thread (one BLAS thread), so that the probe takes a small share of one core beside what it
watches.

    .venv/bin/python tools/stall_probe.py --seconds 400 [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads its BLAS
    os.environ[_variable] = "1"  # numpy's matmul would otherwise wake a BLAS thread per core, which spin after it

import numpy as np  # noqa: E402

PERIOD_S = 0.01


def fixed_work(matrix: np.ndarray) -> float:
    """About 1 ms of single-threaded work on this repository's 2-core machine."""
    total = 0.0
    for _ in range(3):
        total += float((matrix @ matrix).sum())
    return total


def probe(seconds: float) -> list[tuple[float, float, float]]:
    """(seconds since the start, wall ms, thread CPU ms) of each run of the work."""
    matrix = np.random.default_rng(0).random((150, 150))
    samples = []
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        wall, cpu = time.perf_counter(), time.thread_time()
        fixed_work(matrix)
        samples.append((time.monotonic() - start, (time.perf_counter() - wall) * 1e3, (time.thread_time() - cpu) * 1e3))
        time.sleep(PERIOD_S)
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=400.0)
    parser.add_argument("--factor", type=float, default=5.0, help="list the runs over this multiple of the median")
    parser.add_argument("--json", type=Path, help="write the median and the listed runs as JSON")
    args = parser.parse_args()
    samples = probe(args.seconds)
    median = float(np.median([wall for _, wall, _ in samples]))
    slow = [{"t_s": round(t, 1), "wall_ms": round(wall, 2), "cpu_ms": round(cpu, 2)}
            for t, wall, cpu in samples if wall > args.factor * median]
    print(f"{len(samples)} runs of the work over {args.seconds:.0f} s, median wall {median:.2f} ms; "
          f"{len(slow)} over {args.factor:g}x the median:")
    for s in slow:
        print(f"  t={s['t_s']:7.1f} s  wall {s['wall_ms']:7.2f} ms  cpu {s['cpu_ms']:7.2f} ms")
    if args.json:
        args.json.write_text(json.dumps({"runs": len(samples), "median_wall_ms": median, "slow": slow}, indent=2) + "\n")


if __name__ == "__main__":
    main()
