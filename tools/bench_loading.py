"""Benchmark: load every scene of a data set and extract all its frames (goal: NGSIM in < 60 s on 2 cores;
INTERACTION's maps and 58 recordings loaded in < 60 s).

    .venv/bin/python tools/bench_loading.py --data commonroad:../shared/data/commonroad-ngsim
    .venv/bin/python tools/bench_loading.py --data interaction:../shared/data/interaction --load-only
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

from edge_pred.data import LoadReport, load_scenes, scene_sources
from edge_pred.data.windows import extract_frames
from edge_pred.evaluate import DEFAULT_STRIDE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="commonroad:../shared/data/commonroad-ngsim")
    parser.add_argument("--split", default="all")
    parser.add_argument("--stride", type=int, default=DEFAULT_STRIDE)
    parser.add_argument("--load-only", action="store_true", help="load the scenes (maps and tracks), extract no frame")
    parser.add_argument("--profile", action="store_true", help="print the top functions by cumulative time")
    args = parser.parse_args()
    profiler = cProfile.Profile() if args.profile else None
    if profiler:
        profiler.enable()
    sources = scene_sources(args.data, args.split)
    report = LoadReport()
    load_s = extract_s = 0.0
    frames = targets = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    scenes = load_scenes(sources, report)
    while True:
        t = time.perf_counter()
        scene = next(scenes, None)
        load_s += time.perf_counter() - t
        if scene is None:
            break
        t = time.perf_counter()
        for frame in () if args.load_only else extract_frames(scene, args.stride):
            frames += 1
            targets += int(frame.is_target.sum())
        extract_s += time.perf_counter() - t
    total, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    if profiler:
        profiler.disable()
    print(f"{args.data} ({args.split}, stride {args.stride}): {report.loaded} scenes loaded, "
          f"{len(report.skipped)} skipped, {frames} frames, {targets} targets")
    print(f"load {load_s:.1f} s + frames {extract_s:.1f} s = total {total:.1f} s wall, {cpu:.1f} s CPU (goal < 60 s)")
    if profiler:
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(20)


if __name__ == "__main__":
    main()
