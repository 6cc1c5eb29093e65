"""Argoverse 2 motion forecasting scenarios: `scenario_<id>.parquet` + `log_map_archive_<id>.json`.

Layout: one folder per scenario, `<root>/<split>/<id>/` holding both files (the names are matched by the
glob patterns `scenario_*.parquet` and `log_map_archive_*.json`).

Parquet (one row per observed state, read with pyarrow; the av2-api's serialisation):
    observed (bool, in the 5 s history), track_id (str), object_type (str: vehicle, bus, pedestrian,
    motorcyclist, cyclist, riderless_bicycle, static, background, construction, unknown),
    object_category (int: 0 fragment, 1 unscored, 2 scored, 3 focal), timestep (int, 0..num_timestamps-1),
    position_x, position_y (m, city frame), heading (rad), velocity_x, velocity_y (m/s);
    per-scenario columns repeated on every row: scenario_id, start_timestamp, end_timestamp (ns),
    num_timestamps (110 = 11 s at 10 Hz), focal_track_id, city.
    A track has rows only where it was seen; steps without a row, or with a non-finite position,
    heading or velocity, are invalid. Every track is kept; classes map to vehicle (vehicle, bus),
    cyclist (cyclist, motorcyclist), pedestrian, static (static, background, construction,
    riderless_bicycle) and unknown. AV2 has no object sizes: a typical size per object type is used.

Map JSON (the av2-api's `ArgoverseStaticMap.from_json` layout):
    {"lane_segments": {"<id>": {"id", "lane_type" (VEHICLE|BUS|BIKE), "is_intersection",
        "left_lane_boundary": [{"x","y","z"}...], "right_lane_boundary": [...], "left_lane_mark_type",
        "right_lane_mark_type", "predecessors": [ids], "successors": [ids], "left_neighbor_id": id|null,
        "right_neighbor_id": id|null, optional "centerline": [{"x","y","z"}...]}},
     "drivable_areas": {"<id>": {"id", "area_boundary": [{"x","y","z"}...]}},
     "pedestrian_crossings": {"<id>": {"id", "edge1": [...], "edge2": [...]}}}
    Lanes: VEHICLE and BUS segments (BIKE lanes are not vehicle goals and are left out). Centerline =
    the map's `centerline` when present, otherwise the mean of the two boundaries after resampling both
    to the same number of points. Neighbours are kept only when they drive the same direction. The local
    map is cropped around the ego trajectory, so references to segments outside it are dropped. The
    drivable area is the union of the `drivable_areas` polygons (of the lane polygons when that object is
    empty). Pedestrian crossings are not used.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from edge_pred.errors import MapError, SceneError
from edge_pred.maps import Lane, LaneMap, resample_polyline
from edge_pred.scene import Scene

TRACK_COLUMNS = (
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
)
SCENARIO_COLUMNS = (
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
)
CLASS_OF_TYPE = {
    "vehicle": "vehicle",
    "bus": "vehicle",
    "cyclist": "cyclist",
    "motorcyclist": "cyclist",
    "pedestrian": "pedestrian",
    "riderless_bicycle": "static",
    "static": "static",
    "background": "static",
    "construction": "static",
    "unknown": "unknown",
}
SIZE_OF_TYPE = {  # (length, width) in metres, typical values (AV2 has no sizes)
    "vehicle": (4.5, 1.9),
    "bus": (12.0, 2.5),
    "cyclist": (1.8, 0.7),
    "motorcyclist": (2.1, 0.8),
    "pedestrian": (0.6, 0.6),
    "riderless_bicycle": (1.8, 0.7),
}
UNKNOWN_SIZE = (1.0, 1.0)
VEHICLE_LANE_TYPES = {"VEHICLE", "BUS"}
LANE_KEYS = ("id", "left_lane_boundary", "right_lane_boundary", "predecessors", "successors")


def find_av2_scenarios(root: Path) -> list[Path]:
    """Scenario folders (those holding a `scenario_*.parquet`) under root, root itself included, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no such folder: {root}")
    return sorted({p.parent for p in root.rglob("scenario_*.parquet")})


def _xy(points: object, where: str) -> np.ndarray:
    """A list of {"x", "y", ...} dicts to a finite (N, 2) float64 array."""
    try:
        xy = np.asarray([(float(p["x"]), float(p["y"])) for p in points], dtype=float)  # type: ignore[union-attr]
    except (TypeError, KeyError, ValueError) as exc:
        raise SceneError(f"{where}: bad point list ({exc!r})") from None
    if xy.ndim != 2 or len(xy) < 2:
        raise SceneError(f"{where}: needs at least 2 points, got {len(xy)}")
    if not np.isfinite(xy).all():
        raise SceneError(f"{where}: non-finite coordinates")
    return xy


def centerline_from_boundaries(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Mean of the two boundaries (both in driving direction) resampled to the same number of points."""
    num = max(len(left), len(right))
    return (resample_polyline(left, num) + resample_polyline(right, num)) / 2.0


def same_direction(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether polylines a (N, 2) and b (M, 2) run the same way (their start-to-end vectors agree)."""
    return float(np.dot(a[-1] - a[0], b[-1] - b[0])) > 0.0


def with_consistent_topology(
    lanes: list[Lane], name: str, drivable_polygons: list[np.ndarray] | None = None
) -> LaneMap:
    """A LaneMap of lanes whose references to absent lanes are dropped and whose neighbours that drive
    the other way are cleared (cropped or pruned maps name lanes outside them)."""
    by_id = {lane.lane_id: lane for lane in lanes}
    for lane in lanes:
        lane.successors = [s for s in lane.successors if s in by_id]
        lane.predecessors = [p for p in lane.predecessors if p in by_id]
        for side in ("left_neighbour", "right_neighbour"):
            other = by_id.get(getattr(lane, side) or "")
            if other is None or not same_direction(lane.centerline, other.centerline):
                setattr(lane, side, None)
    try:
        return LaneMap(lanes, name=name, drivable_polygons=drivable_polygons)
    except MapError as exc:
        raise SceneError(str(exc)) from None


def _optional_id(value: object) -> str | None:
    return None if value is None else str(value)


def _lane(key: str, segment: object, name: str) -> Lane | None:
    """One lane segment, or None for a segment that is not a vehicle lane."""
    where = f"{name}: lane segment {key}"
    if not isinstance(segment, dict):
        raise SceneError(f"{where}: not an object")
    missing = [k for k in LANE_KEYS if k not in segment]
    if missing:
        raise SceneError(f"{where}: missing field(s) {', '.join(missing)}")
    if segment.get("lane_type", "VEHICLE") not in VEHICLE_LANE_TYPES:
        return None
    left = _xy(segment["left_lane_boundary"], where + " left_lane_boundary")
    right = _xy(segment["right_lane_boundary"], where + " right_lane_boundary")
    if "centerline" in segment:
        centerline = _xy(segment["centerline"], where + " centerline")
    else:
        centerline = centerline_from_boundaries(left, right)
    return Lane(
        lane_id=str(segment["id"]),
        centerline=centerline,
        left=left,
        right=right,
        successors=[str(s) for s in segment["successors"]],
        predecessors=[str(p) for p in segment["predecessors"]],
        left_neighbour=_optional_id(segment.get("left_neighbor_id")),
        right_neighbour=_optional_id(segment.get("right_neighbor_id")),
    )


def _drivable_polygons(areas: object, name: str) -> list[np.ndarray]:
    if not isinstance(areas, dict):
        raise SceneError(f"{name}: drivable_areas is not an object")
    polygons = []
    for key, area in areas.items():
        where = f"{name}: drivable area {key}"
        if not isinstance(area, dict) or "area_boundary" not in area:
            raise SceneError(f"{where}: missing area_boundary")
        ring = _xy(area["area_boundary"], where + " area_boundary")
        if len(ring) < 3:
            raise SceneError(f"{where}: area_boundary needs at least 3 points, got {len(ring)}")
        polygons.append(ring)
    return polygons


def parse_av2_map(json_path: Path) -> LaneMap:
    """Read a `log_map_archive_*.json` into a LaneMap (see the module docstring for the rules)."""
    name = str(json_path)
    try:
        data = json.loads(Path(json_path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"{name}: not a readable JSON map ({exc})") from None
    if not isinstance(data, dict):
        raise SceneError(f"{name}: the map is not a JSON object")
    for key in ("lane_segments", "drivable_areas"):
        if key not in data:
            raise SceneError(f"{name}: missing {key}")
    segments = data["lane_segments"]
    if not isinstance(segments, dict) or not segments:
        raise SceneError(f"{name}: the map has no lane segments")
    lanes = [lane for key, seg in segments.items() if (lane := _lane(str(key), seg, name)) is not None]
    if not lanes:
        raise SceneError(f"{name}: the map has no vehicle lane segments")
    polygons = _drivable_polygons(data["drivable_areas"], name)
    return with_consistent_topology(lanes, name, polygons or None)


def _one_file(directory: Path, pattern: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise SceneError(f"{directory}: expected one {pattern}, found {len(found)}")
    return found[0]


def _read_table(path: Path) -> pa.Table:
    name = str(path)
    try:
        schema = pq.read_schema(path)
        missing = [c for c in TRACK_COLUMNS + SCENARIO_COLUMNS if c not in schema.names]
        if missing:
            raise SceneError(f"{name}: missing column(s) {', '.join(missing)}")
        table = pq.read_table(path, columns=list(TRACK_COLUMNS + SCENARIO_COLUMNS))
    except (pa.ArrowException, OSError) as exc:
        raise SceneError(f"{name}: not a readable parquet file ({exc})") from None
    if table.num_rows == 0:
        raise SceneError(f"{name}: no track states")
    return table


def _floats(table: pa.Table, column: str) -> np.ndarray:
    return table.column(column).to_numpy(zero_copy_only=False).astype(float)


def _scenario_value(table: pa.Table, column: str, name: str) -> object:
    value = table.column(column)[0].as_py()
    if value is None:
        raise SceneError(f"{name}: {column} is empty")
    return value


def _timesteps(table: pa.Table, num_steps: int, name: str) -> np.ndarray:
    column = table.column("timestep")
    steps = column.to_numpy(zero_copy_only=False)
    if column.null_count or num_steps < 1 or not np.array_equal(steps, np.round(steps)):
        raise SceneError(f"{name}: timestep has empty or non-integer values")
    steps = steps.astype(np.int64)
    if steps.min() < 0 or steps.max() >= num_steps:
        raise SceneError(f"{name}: timestep outside 0..{num_steps - 1} (num_timestamps)")
    return steps


def _on_grid(
    table: pa.Table, rows: tuple[np.ndarray, np.ndarray], columns: tuple[str, ...], count: int, num_steps: int
) -> np.ndarray:
    """The float columns scattered to (agent, step) = rows of a (count, num_steps, len(columns)) NaN grid."""
    grid = np.full((count, num_steps, len(columns)), np.nan)
    grid[rows] = np.stack([_floats(table, c) for c in columns], axis=1)
    return grid


def load_av2(directory: Path) -> Scene:
    """Read one scenario folder into a Scene on its 10 Hz grid (see the module docstring)."""
    directory = Path(directory)
    parquet = _one_file(directory, "scenario_*.parquet")
    lane_map = parse_av2_map(_one_file(directory, "log_map_archive_*.json"))
    name = str(parquet)
    table = _read_table(parquet)
    num_steps = int(_scenario_value(table, "num_timestamps", name))
    track_of_row = [str(t) for t in table.column("track_id").to_pylist()]
    agent_ids = list(dict.fromkeys(track_of_row))
    index_of = {t: i for i, t in enumerate(agent_ids)}
    row_agent = np.asarray([index_of[t] for t in track_of_row])
    steps = _timesteps(table, num_steps, name)
    if len(np.unique(row_agent * num_steps + steps)) != len(steps):
        raise SceneError(f"{name}: a track has two rows for the same timestep")
    count = len(agent_ids)
    positions = _on_grid(table, (row_agent, steps), ("position_x", "position_y"), count, num_steps)
    velocities = _on_grid(table, (row_agent, steps), ("velocity_x", "velocity_y"), count, num_steps)
    headings = _on_grid(table, (row_agent, steps), ("heading",), count, num_steps)[..., 0]
    valid = np.isfinite(positions).all(-1) & np.isfinite(headings) & np.isfinite(velocities).all(-1)
    _, first_row = np.unique(row_agent, return_index=True)
    types = table.column("object_type").to_pylist()
    object_types = [str(types[row]) for row in first_row]
    focal_id = str(_scenario_value(table, "focal_track_id", name))
    if focal_id not in index_of:
        raise SceneError(f"{name}: focal_track_id {focal_id} has no track")
    start_ns = int(_scenario_value(table, "start_timestamp", name))
    end_ns = int(_scenario_value(table, "end_timestamp", name))
    return Scene(
        scene_id=str(_scenario_value(table, "scenario_id", name)),
        agent_ids=agent_ids,
        classes=[CLASS_OF_TYPE.get(t, "unknown") for t in object_types],
        positions=np.where(valid[..., None], positions, np.nan),
        headings=np.where(valid, headings, np.nan),
        velocities=np.where(valid[..., None], velocities, np.nan),
        valid=valid,
        sizes=np.asarray([SIZE_OF_TYPE.get(t, UNKNOWN_SIZE) for t in object_types], dtype=float),
        lane_map=lane_map,
        focal=[index_of[focal_id]],
        timestamps_ns=np.round(np.linspace(start_ns, end_ns, num_steps)).astype(np.int64),
    )
