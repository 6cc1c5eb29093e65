"""Benchmark: candidate lane lookup and feature building on the Lankershim maps (goal: median < 0.5 ms per agent).

Poses are real: every --every-th observed (position, heading, speed) of every vehicle of the Lankershim
files (or of `--data`: a folder of CommonRoad files or a data spec, e.g. INTERACTION recordings), looked
up on its own scene's map, with lanes over `--lane-horizon` seconds (default: the shipped
model's, from its manifest). Three measurements, wall and thread CPU time:
  - single: `LaneMap.candidate_lanes` per agent, one call each;
  - frame lanes: `features.lookup_lanes` for all agents observed at one step (the serve/train lookup:
    one `LaneMap.candidate_lanes_batch` call), divided by the agents of the frame;
  - frame features: `features.build_features` of that frame's history and candidates, per agent.

    .venv/bin/python tools/bench_lanes.py --data ../shared/data/commonroad-ngsim/Lankershim [--profile]
    .venv/bin/python tools/bench_lanes.py --against /tmp/before    # in-process A/B of the frame lookup
    .venv/bin/python tools/bench_lanes.py --data interaction:../shared/data/interaction/tracks/DR_USA_Roundabout_FT

`--against TREE`: another checkout's `edge_pred/maps.py` and lane kernels (e.g. `git archive REV | tar -x -C
TREE`) build a second LaneMap of each scene, and every frame's lookup (`LaneMap.candidate_lanes_batch` of all
agents present, as `features.lookup_lanes` calls it) runs with both maps in turn, in one process (in turn
which goes first), so that the machine's load hits both alike; the candidates must be the same (bit for
bit), and the thread CPU per object of each is printed.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import pstats
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's edge_pred, not the installed one

from edge_pred.contract import MAX_LANES, OBS_STEPS  # noqa: E402
from edge_pred.data import LoadReport, load_scenes, scene_sources  # noqa: E402
from edge_pred.data.windows import frame_history  # noqa: E402
from edge_pred.export.manifest import load_manifest  # noqa: E402
from edge_pred.features import agent_yaw, build_features, lookup_lanes  # noqa: E402

SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "export" / "lane_attention.onnx"


class Timer:
    """Wall and thread CPU milliseconds of timed calls, each divided by a count, optionally profiled."""

    def __init__(self, profiler: cProfile.Profile | None) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.profiler = profiler

    def __call__(self, fn: Callable, count: int, *args):
        if self.profiler:
            self.profiler.enable()
        start, cpu_start = time.perf_counter_ns(), time.thread_time_ns()
        out = fn(*args)
        self.wall.append((time.perf_counter_ns() - start) / 1e6 / count)
        self.cpu.append((time.thread_time_ns() - cpu_start) / 1e6 / count)
        if self.profiler:
            self.profiler.disable()
        return out

    def line(self, name: str) -> str:
        wall, cpu = np.array(self.wall), np.array(self.cpu)
        return (f"{name}: wall median {np.median(wall):.3f} ms, p99 {np.percentile(wall, 99):.3f} ms; "
                f"thread CPU median {np.median(cpu):.3f} ms, p99 {np.percentile(cpu, 99):.3f} ms ({len(wall)} samples)")


def _module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def other_maps_module(tree: Path):
    """TREE/edge_pred/maps.py as a module of its own, with TREE's lane kernels (what else of edge_pred they
    import, the errors and the kernels' compile decorator, is this tree's)."""
    ours = sys.modules["edge_pred.kernels.lanes"]
    sys.modules["edge_pred.kernels.lanes"] = _module("other_lane_kernels", tree / "edge_pred" / "kernels" / "lanes.py")
    try:
        return _module("other_maps", tree / "edge_pred" / "maps.py")
    finally:
        sys.modules["edge_pred.kernels.lanes"] = ours


def per_agent(found) -> list[list]:
    """A batched lookup's candidates as records per agent, from a tree that returns arrays (`FrameLanes`) or one
    that returns the lists."""
    return [found.of_agent(i) for i in range(found.num_agents)] if hasattr(found, "of_agent") else found


def same_candidates(ours: list[list], theirs: list[list]) -> bool:
    return all(
        len(a) == len(b) and all(
            x.lane_ids == y.lane_ids and x.polyline.tobytes() == y.polyline.tobytes()
            and (x.lateral_offset, x.heading_error, x.cost) == (y.lateral_offset, y.heading_error, y.cost)
            for x, y in zip(a, b))
        for a, b in zip(ours, theirs)
    )


def compare_lookups(scenes: list, tree: Path, every: int, max_lanes: int, horizon_s: float) -> None:
    """Every frame's batched lookup with this tree's maps and with TREE's, alternating; thread CPU per object."""
    other = other_maps_module(tree)
    times: dict[str, list[float]] = {"this tree": [], str(tree): []}
    for scene in scenes:
        lanes = list(scene.lane_map.lanes.values())
        maps = {"this tree": scene.lane_map, str(tree): other.LaneMap(
            [other.Lane(**{f: getattr(lane, f) for f in other.Lane.__dataclass_fields__}) for lane in lanes], "other")}
        for t0 in range(OBS_STEPS - 1, scene.num_steps, every):
            present = np.flatnonzero(scene.valid[:, t0])
            if len(present) == 0:
                continue
            history = frame_history(scene, t0, present)
            pose = (history.positions[:, -1], agent_yaw(history), np.linalg.norm(np.nan_to_num(history.velocities[:, -1]), axis=1))
            found = {}
            order = list(maps.items()) if t0 % 2 else list(maps.items())[::-1]  # neither always goes first
            for name, lane_map in order:
                start = time.thread_time_ns()
                found[name] = lane_map.candidate_lanes_batch(*pose, max_lanes, horizon_s)  # the serve / train lookup
                times[name].append((time.thread_time_ns() - start) / 1e6 / len(present))
            if not same_candidates(per_agent(found["this tree"]), per_agent(found[str(tree)])):
                raise SystemExit(f"the candidates differ at step {t0} of {scene.scene_id}")
    for name, ms in times.items():
        print(f"candidate_lanes_batch per object of a frame, {name}: thread CPU median {np.median(ms):.4f} ms, "
              f"mean {np.mean(ms):.4f} ms ({len(ms)} frames, the same candidates)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data/commonroad-ngsim/Lankershim",
                        help="folder of CommonRoad files, or a data spec (interaction:PATH, ...: edge_pred.data)")
    parser.add_argument("--every", type=int, default=5, help="use every Nth observed pose / every Nth step as a frame")
    parser.add_argument("--max-lanes", type=int, default=MAX_LANES)
    parser.add_argument("--lane-horizon", type=float, default=load_manifest(SHIPPED_MODEL).lane_horizon_s,
                        help="seconds of lane ahead at each agent's speed (default: the shipped model's manifest's)")
    parser.add_argument("--profile", action="store_true", help="print the top functions by cumulative time")
    parser.add_argument("--against", type=Path, help="another checkout: in-process A/B of its lane lookup")
    args = parser.parse_args()
    spec = args.data if ":" in args.data else f"commonroad:{args.data}"
    scenes = list(load_scenes(scene_sources(spec, "all"), LoadReport()))
    if args.against:
        compare_lookups(scenes, args.against, args.every, args.max_lanes, args.lane_horizon)
        return
    profiler = cProfile.Profile() if args.profile else None
    single, lanes, features = Timer(profiler), Timer(profiler), Timer(profiler)
    counts, frame_sizes = [], []
    for scene in scenes:
        lane_map = scene.lane_map
        agent, step = np.nonzero(scene.valid)
        for a, t in zip(agent[:: args.every], step[:: args.every]):
            speed = float(np.linalg.norm(scene.velocities[a, t]))
            cands = single(lane_map.candidate_lanes, 1, scene.positions[a, t], float(scene.headings[a, t]), speed, args.max_lanes,
                           args.lane_horizon)
            counts.append(len(cands))
        for t0 in range(OBS_STEPS - 1, scene.num_steps, args.every):
            present = np.flatnonzero(scene.valid[:, t0])
            if len(present) == 0:
                continue
            history = frame_history(scene, t0, present)
            wanted = np.ones(len(present), dtype=bool)
            cands = lanes(lookup_lanes, len(present), history, lane_map, wanted, args.max_lanes, args.lane_horizon)
            features(build_features, len(present), history, cands, args.max_lanes)
            frame_sizes.append(len(present))
    print(f"{len(scenes)} maps, {len(counts)} agent poses, {np.mean(counts):.2f} candidates per agent "
          f"({np.mean(np.array(counts) == 0) * 100:.1f}% none); {len(frame_sizes)} frames of "
          f"{np.mean(frame_sizes):.1f} agents (max {max(frame_sizes)}); lanes over {args.lane_horizon:g} s")
    print(single.line("candidate_lanes, one agent per call"))
    print(lanes.line("lookup_lanes per agent of a frame"))
    print(features.line("build_features per agent of a frame"))
    if profiler:
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(20)


if __name__ == "__main__":
    main()
