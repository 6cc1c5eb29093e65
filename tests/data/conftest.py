"""Writers of small Argoverse 1 / 2 files in the real formats (the full datasets are not on this machine)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from edge_pred.data.av1 import CSV_COLUMNS

AV2_START_NS = 1_650_000_000_000_000_000
AV2_STEPS = 110
AV2_ID = "0a1b2c3d-0000-4000-8000-000000000001"


def points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 12.5} for x, y in xy]


def line(x0: float, x1: float, y: float, n: int) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


def lane_segment(seg_id: int, left: np.ndarray, right: np.ndarray, **fields) -> dict:
    segment = {
        "id": seg_id,
        "is_intersection": False,
        "lane_type": "VEHICLE",
        "left_lane_boundary": points(left),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_boundary": points(right),
        "right_lane_mark_type": "SOLID_WHITE",
        "predecessors": [],
        "successors": [],
        "left_neighbor_id": None,
        "right_neighbor_id": None,
    }
    segment.update(fields)
    return segment


def av2_map() -> dict:
    """Eastbound lanes 1 (y=0) -> 2 and 3 (y=3.5); westbound 5 (y=7); a bike lane 6 (y=-3.5).

    Lane 1's boundaries have different point counts and no centerline (computed from them); lane 2 carries
    an explicit centerline; lane 3 names the opposite lane 5 as its left neighbour; lane 1 names lane 999,
    outside the local map, as a successor, and the bike lane as its right neighbour.
    """
    segments = [
        lane_segment(1, line(0, 60, 1.75, 4), line(0, 60, -1.75, 7), successors=[2, 999], left_neighbor_id=3,
                     right_neighbor_id=6),
        lane_segment(2, line(60, 120, 1.75, 5), line(60, 120, -1.75, 5), predecessors=[1],
                     centerline=points(line(60, 120, 0.2, 9))),
        lane_segment(3, line(0, 60, 5.25, 5), line(0, 60, 1.75, 5), right_neighbor_id=1, left_neighbor_id=5),
        lane_segment(5, line(60, 0, 5.25, 5), line(60, 0, 8.75, 5)),
        lane_segment(6, line(0, 60, -1.75, 3), line(0, 60, -3.5, 3), lane_type="BIKE", left_neighbor_id=1),
    ]
    area = [[-5.0, -2.5], [125.0, -2.5], [125.0, 9.5], [-5.0, 9.5]]
    return {
        "pedestrian_crossings": {
            "40": {"id": 40, "edge1": points(np.array([[30.0, -2.0], [30.0, 9.0]])),
                   "edge2": points(np.array([[33.0, -2.0], [33.0, 9.0]]))}
        },
        "lane_segments": {str(s["id"]): s for s in segments},
        "drivable_areas": {"7": {"id": 7, "area_boundary": points(np.array(area))}},
    }


def av2_tracks() -> dict[str, list]:
    """Focal F (vehicle, 10 m/s along y=0, all 110 steps), bus B (lane 3, NaN x at step 50), pedestrian P."""
    rows: dict[str, list] = {c: [] for c in (
        "observed", "track_id", "object_type", "object_category", "timestep",
        "position_x", "position_y", "heading", "velocity_x", "velocity_y")}

    def add(track: str, kind: str, category: int, step: int, x: float, y: float, heading: float, vx: float, vy: float):
        for key, value in zip(rows, (step < 50, track, kind, category, step, x, y, heading, vx, vy)):
            rows[key].append(value)

    for t in range(AV2_STEPS):
        add("F", "vehicle", 3, t, 5.0 + t, 0.1, 0.0, 10.0, 0.0)
    for t in range(AV2_STEPS):
        add("B", "bus", 2, t, float("nan") if t == 50 else 2.0 + 0.8 * t, 3.5, 0.0, 8.0, 0.0)
    for t in range(10, 41):
        add("P", "pedestrian", 1, t, 30.0, -2.0 + 0.1 * (t - 10), 1.57, 0.0, 1.0)
    return rows


def write_av2_scenario(
    root: Path, scenario_id: str = AV2_ID, rows: dict | None = None, the_map: dict | None = None,
    focal: str = "F", num_steps: int = AV2_STEPS,
) -> Path:
    """A scenario folder in the AV2 layout; returns the folder."""
    folder = root / scenario_id
    folder.mkdir(parents=True)
    rows = av2_tracks() if rows is None else rows
    n = len(rows["track_id"])
    columns = dict(rows)
    columns.update(
        scenario_id=[scenario_id] * n,
        start_timestamp=[AV2_START_NS] * n,
        end_timestamp=[AV2_START_NS + (num_steps - 1) * 100_000_000] * n,
        num_timestamps=[num_steps] * n,
        focal_track_id=[focal] * n,
        city=["PIT"] * n,
    )
    pq.write_table(pa.table(columns), folder / f"scenario_{scenario_id}.parquet")
    (folder / f"log_map_archive_{scenario_id}.json").write_text(json.dumps(av2_map() if the_map is None else the_map))
    return folder


def scene_to_av2(scene, root: Path) -> Path:
    """Write a Scene (with bounded lanes) as an AV2 scenario folder: integer lane ids, no centerlines."""
    number = {lane_id: i + 1 for i, lane_id in enumerate(scene.lane_map.lanes)}
    segments = {}
    for lane_id, lane in scene.lane_map.lanes.items():
        segments[str(number[lane_id])] = lane_segment(
            number[lane_id], lane.left, lane.right,
            successors=[number[s] for s in lane.successors], predecessors=[number[p] for p in lane.predecessors],
            left_neighbor_id=number.get(lane.left_neighbour), right_neighbor_id=number.get(lane.right_neighbour))
    agent, step = np.nonzero(scene.valid)
    rows = {
        "observed": (step < 50).tolist(),
        "track_id": [scene.agent_ids[a] for a in agent],
        "object_type": ["vehicle"] * len(agent),
        "object_category": [3 if a in scene.focal else 1 for a in agent],
        "timestep": step.tolist(),
        "position_x": scene.positions[agent, step, 0].tolist(),
        "position_y": scene.positions[agent, step, 1].tolist(),
        "heading": scene.headings[agent, step].tolist(),
        "velocity_x": scene.velocities[agent, step, 0].tolist(),
        "velocity_y": scene.velocities[agent, step, 1].tolist(),
    }
    return write_av2_scenario(root, scene.scene_id, rows, {"lane_segments": segments, "drivable_areas": {}},
                              focal=scene.agent_ids[scene.focal[0]], num_steps=scene.num_steps)


@pytest.fixture
def av2_root(tmp_path: Path) -> Path:
    root = tmp_path / "av2" / "val"
    write_av2_scenario(root)
    return tmp_path / "av2"


AV1_T0 = 315_969_629.0


def av1_map_xml(ways: str | None = None) -> str:
    """Eastbound 100 (y=0, x 0..50) -> 101 (x 50..100), left neighbour 102 (y=3.5) whose left neighbour
    103 drives west; 100 names the pruned-away lane 555 as a successor."""
    nodes = []
    coords = [(x, 0.0) for x in (0, 25, 50, 75, 100)] + [(x, 3.5) for x in (0, 25, 50)]
    coords += [(x, 7.0) for x in (50, 25, 0)]
    for i, (x, y) in enumerate(coords):
        nodes.append(f'<node id="{i}" x="{x}" y="{y}" />')
    default_ways = """
<way lane_id="100"><tag k="has_traffic_control" v="False" /><tag k="turn_direction" v="NONE" />
 <tag k="is_intersection" v="False" /><tag k="l_neighbor_id" v="102" /><tag k="r_neighbor_id" v="None" />
 <nd ref="0" /><nd ref="1" /><nd ref="2" /><tag k="successor" v="101" /><tag k="successor" v="555" /></way>
<way lane_id="101"><tag k="has_traffic_control" v="False" /><tag k="turn_direction" v="NONE" />
 <tag k="is_intersection" v="False" /><tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />
 <nd ref="2" /><nd ref="3" /><nd ref="4" /><tag k="predecessor" v="100" /></way>
<way lane_id="102"><tag k="has_traffic_control" v="False" /><tag k="turn_direction" v="NONE" />
 <tag k="is_intersection" v="False" /><tag k="l_neighbor_id" v="103" /><tag k="r_neighbor_id" v="100" />
 <nd ref="5" /><nd ref="6" /><nd ref="7" /></way>
<way lane_id="103"><tag k="has_traffic_control" v="True" /><tag k="turn_direction" v="LEFT" />
 <tag k="is_intersection" v="True" /><tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />
 <nd ref="8" /><nd ref="9" /><nd ref="10" /></way>"""
    body = "\n".join(nodes) + (default_ways if ways is None else ways)
    return f"<ArgoverseVectorMap>\n{body}\n</ArgoverseVectorMap>\n"


def av1_csv_rows() -> list[tuple]:
    """AGENT at 10 m/s along y=0 (timestamps jittered by up to 4 ms), AV along y=3.5, a parked car, and an
    OTHERS track with an empty X at its 3rd step; 50 steps."""
    rows = []
    jitter = 0.004 * np.sin(np.arange(50))
    for t in range(50):
        stamp = AV1_T0 + 0.1 * t + jitter[t]
        rows.append((stamp, "00000000-0000-0000-0000-000000000000", "AV", 1.0 + 0.8 * t, 3.5, "PIT"))
        rows.append((stamp, "00000000-0000-0000-0000-00000000a9e1", "AGENT", 5.0 + 1.0 * t, 0.0, "PIT"))
        rows.append((stamp, "00000000-0000-0000-0000-0000000000aa", "OTHERS", 40.0, 7.0, "PIT"))
        if t < 10:
            x = "" if t == 2 else 20.0 + t
            rows.append((stamp, "00000000-0000-0000-0000-0000000000bb", "OTHERS", x, 0.0, "PIT"))
    return rows


def write_av1_csv(path: Path, rows: list[tuple] | None = None, header: str = ",".join(CSV_COLUMNS)) -> Path:
    lines = [header] + [",".join(str(v) for v in row) for row in (av1_csv_rows() if rows is None else rows)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def av1_dirs(tmp_path: Path) -> tuple[Path, Path]:
    """(folder of sequence CSVs, folder of vector maps)."""
    maps = tmp_path / "map_files"
    maps.mkdir()
    (maps / "pruned_argoverse_PIT_10314_vector_map.xml").write_text(av1_map_xml())
    write_av1_csv(tmp_path / "forecasting" / "val" / "data" / "2645.csv")
    return tmp_path / "forecasting", maps
