"""Benchmark: loading the Lanelet2 maps in ../shared (goal: all INTERACTION maps well under 10 s in all).

Each map is loaded --repeat times in one process (the first load of the process also pays pyproj's and
numba's start-up; the table shows the first and the best of the others); one line per map: lanes, lanelets
left out (not for vehicles / degenerate), successor links, first and best load seconds, and the drivable
area's first build (lazy in LaneMap, so not part of a load).

    .venv/bin/python tools/bench_maps.py [--shared ../shared/data] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from edge_pred.data.lanelet2 import MgrsProjection, Projection, UtmProjection, read_lanelet2

REPO = Path(__file__).resolve().parents[1]


def maps(shared: Path) -> list[tuple[Path, Projection]]:
    out: list[tuple[Path, Projection]] = []
    for path in sorted((shared / "interaction" / "maps").glob("*.osm")):
        # INTERACTION: UTM about (0, 0); Lanelet2's example map: about its own origin (49 N, 8.4 E)
        out.append((path, UtmProjection(49.0, 8.4) if path.stem == "lanelet2_mapping_example" else UtmProjection()))
    out += [(path, MgrsProjection()) for path in sorted((shared / "maps-autoware").glob("*/lanelet2_map.osm"))]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"{'map':32} {'projection':36} {'lanes':>5} {'left out':>8} {'succ':>5} {'first s':>8} {'best s':>7} {'area s':>7}")
    total = {"interaction": 0.0, "maps-autoware": 0.0}
    for path, projection in maps(args.shared):
        times = []
        for _ in range(max(1, args.repeat)):
            start = time.perf_counter()
            result = read_lanelet2(path, projection)
            times.append(time.perf_counter() - start)
        start = time.perf_counter()
        _ = result.lane_map.drivable_area
        area_s = time.perf_counter() - start
        lanes = result.lane_map.lanes.values()
        left_out = f"{len(result.not_for_vehicles)}/{len(result.degenerate)}"
        best = min(times[1:]) if len(times) > 1 else times[0]
        total[path.relative_to(args.shared).parts[0]] += times[0]
        print(f"{result.lane_map.name:32} {projection!r:36} {len(result.lane_map):5d} {left_out:>8} "
              f"{sum(len(lane.successors) for lane in lanes):5d} {times[0]:8.3f} {best:7.3f} {area_s:7.3f}")
    print(f"first loads: INTERACTION maps {total['interaction']:.2f} s in all, Autoware maps {total['maps-autoware']:.2f} s")


if __name__ == "__main__":
    main()
