"""Benchmark: candidate lane lookup for one agent on the Lankershim maps (goal: median < 0.5 ms).

Poses are real: every observed (position, heading, speed) of every vehicle of the Lankershim files, each
looked up on its own scene's map with `LaneMap.candidate_lanes` (the call `features.lookup_lanes` makes
per agent).

    .venv/bin/python tools/bench_lanes.py --data ../shared/data/commonroad-ngsim/Lankershim
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import numpy as np

from edge_pred.contract import MAX_LANES
from edge_pred.data import LoadReport, load_scenes, scene_sources


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data/commonroad-ngsim/Lankershim", help="folder of CommonRoad files")
    parser.add_argument("--every", type=int, default=5, help="use every Nth observed step of each track")
    parser.add_argument("--max-lanes", type=int, default=MAX_LANES)
    parser.add_argument("--profile", action="store_true", help="print the top functions by cumulative time")
    args = parser.parse_args()
    scenes = list(load_scenes(scene_sources(f"commonroad:{args.data}", "all"), LoadReport()))
    timings_ms, cpu_ms, counts = [], [], []
    profiler = cProfile.Profile() if args.profile else None
    for scene in scenes:
        lane_map = scene.lane_map
        agent, step = np.nonzero(scene.valid)
        for a, t in zip(agent[:: args.every], step[:: args.every]):
            xy = scene.positions[a, t]
            heading = float(scene.headings[a, t])
            speed = float(np.linalg.norm(scene.velocities[a, t]))
            if profiler:
                profiler.enable()
            start, cpu_start = time.perf_counter_ns(), time.thread_time_ns()
            candidates = lane_map.candidate_lanes(xy, heading, speed, args.max_lanes)
            timings_ms.append((time.perf_counter_ns() - start) / 1e6)
            cpu_ms.append((time.thread_time_ns() - cpu_start) / 1e6)
            if profiler:
                profiler.disable()
            counts.append(len(candidates))
    timings = np.array(timings_ms)
    print(f"{len(scenes)} Lankershim maps, {len(timings)} agent poses, {np.mean(counts):.2f} candidates per agent "
          f"({np.mean(np.array(counts) == 0) * 100:.1f}% none)")
    print(f"candidate_lanes: median {np.median(timings):.3f} ms, p99 {np.percentile(timings, 99):.3f} ms, "
          f"mean {timings.mean():.3f} ms (goal: median < 0.5 ms)")
    print(f"thread CPU time (excludes waiting for the other processes on the machine): median "
          f"{np.median(cpu_ms):.3f} ms, p99 {np.percentile(cpu_ms, 99):.3f} ms")
    if profiler:
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(15)


if __name__ == "__main__":
    main()
