"""Argoverse 1 motion forecasting: sequence CSVs plus the city vector maps (XML).

CSV (one 5 s sequence per file, `<id>.csv`), columns `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`:
    TIMESTAMP in seconds (float, about 10 Hz with jitter), TRACK_ID a string (UUID-like), OBJECT_TYPE one
    of AV (the recording car), AGENT (the focal track) and OTHERS, X and Y in metres in the city frame,
    CITY_NAME (PIT or MIA). Timestamps are snapped to the 0.1 s grid from the first one; when two rows
    of a track land on the same step the later row wins. Rows with non-finite X or Y are invalid steps.
    The CSV has no velocity, heading or size: velocities are finite differences of the positions
    (central where both neighbours are observed, one-sided otherwise, zero for an isolated step), the
    heading is the velocity direction, carried over from the nearest moving step (> 0.5 m/s) when the
    track is (nearly) still, and 0 for a track that never moves. Every track is a vehicle of 4.5 x 1.9 m.

Vector map (`pruned_argoverse_{CITY}_{id}_vector_map.xml`, one per city), a modified OpenStreetMap file:
    <node id="0" x="..." y="..."/> ... and one <way lane_id="..."> per lane segment holding
    <nd ref="node id"/> (the centerline, in driving direction) and
    <tag k="has_traffic_control|turn_direction|is_intersection|l_neighbor_id|r_neighbor_id" v="..."/>
    (neighbour "None" when absent) and repeated <tag k="predecessor|successor" v="lane id"/>.
    AV1 lanes have no boundaries: the centerline is the way itself and the drivable area is the buffered
    centerlines (LaneMap's rule). References to lanes outside the pruned map are dropped and neighbours
    that drive the other way are cleared (the same rule as the Argoverse 2 loader).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from edge_pred.contract import DT_S
from edge_pred.data.av2 import SIZE_OF_TYPE, with_consistent_topology
from edge_pred.maps import Lane, LaneMap
from edge_pred.scene import Scene, SceneError

CSV_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
CSV_TYPES = {
    "TIMESTAMP": pa.float64(),
    "TRACK_ID": pa.string(),
    "OBJECT_TYPE": pa.string(),
    "X": pa.float64(),
    "Y": pa.float64(),
    "CITY_NAME": pa.string(),
}
MAP_PATTERN = "pruned_argoverse_*_vector_map.xml"
MOVING_SPEED_MPS = 0.5


def _way_lane(way: ET.Element, nodes: dict[str, tuple[float, float]], name: str) -> Lane:
    lane_id = way.get("lane_id")
    where = f"{name}: way {lane_id}"
    if lane_id is None:
        raise SceneError(f"{name}: a way without lane_id")
    refs = [nd.get("ref") for nd in way.iter("nd")]
    missing = [r for r in refs if r not in nodes]
    if missing:
        raise SceneError(f"{where}: refers to missing node(s) {', '.join(str(m) for m in missing[:5])}")
    if len(refs) < 2:
        raise SceneError(f"{where}: a centerline needs at least 2 nodes, got {len(refs)}")
    tags: dict[str, str] = {}
    links: dict[str, list[str]] = {"predecessor": [], "successor": []}
    for tag in way.iter("tag"):
        key, value = tag.get("k"), tag.get("v")
        if key in links and value is not None:
            links[key].append(value)
        elif key is not None and value is not None:
            tags[key] = value
    return Lane(
        lane_id=lane_id,
        centerline=np.asarray([nodes[r] for r in refs], dtype=float),
        successors=links["successor"],
        predecessors=links["predecessor"],
        left_neighbour=None if tags.get("l_neighbor_id", "None") == "None" else tags["l_neighbor_id"],
        right_neighbour=None if tags.get("r_neighbor_id", "None") == "None" else tags["r_neighbor_id"],
    )


def parse_av1_map(path: Path) -> LaneMap:
    """One city vector map XML to a LaneMap (see the module docstring)."""
    name = str(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise SceneError(f"{name}: not a readable XML file ({exc})") from None
    nodes: dict[str, tuple[float, float]] = {}
    for node in root.iter("node"):
        try:
            xy = (float(node.get("x")), float(node.get("y")))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise SceneError(f"{name}: node {node.get('id')} has no numeric x, y") from None
        if not (math.isfinite(xy[0]) and math.isfinite(xy[1])):
            raise SceneError(f"{name}: node {node.get('id')} has non-finite coordinates")
        nodes[str(node.get("id"))] = xy
    lanes = [_way_lane(way, nodes, name) for way in root.iter("way")]
    if not lanes:
        raise SceneError(f"{name}: the map has no lanes (way elements)")
    return with_consistent_topology(lanes, name)


def city_of_map(path: Path) -> str:
    """`pruned_argoverse_MIA_10316_vector_map.xml` -> `MIA`."""
    return path.name.split("_")[2]


def load_av1_maps(directory: Path) -> dict[str, LaneMap]:
    """Every city vector map in a folder, by city name."""
    directory = Path(directory)
    files = sorted(directory.glob(MAP_PATTERN)) if directory.is_dir() else []
    if not files:
        raise SceneError(f"{directory}: no {MAP_PATTERN} vector map files")
    maps: dict[str, LaneMap] = {}
    for path in files:
        city = city_of_map(path)
        if city in maps:
            raise SceneError(f"{path}: a second vector map for city {city}")
        maps[city] = parse_av1_map(path)
    return maps


def _read_csv(path: Path) -> pa.Table:
    name = str(path)
    try:
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types=CSV_TYPES))
    except (pa.ArrowException, OSError) as exc:
        raise SceneError(f"{name}: not a readable forecasting CSV ({exc})") from None
    missing = [c for c in CSV_COLUMNS if c not in table.column_names]
    if missing:
        raise SceneError(f"{name}: missing column(s) {', '.join(missing)}")
    if table.num_rows == 0:
        raise SceneError(f"{name}: no rows")
    return table


def finite_difference_velocities(positions: np.ndarray, valid: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """Velocities (A, T, 2) of positions (A, T, 2): central differences where both neighbours are valid,
    one-sided where one is, zero at an isolated step, NaN where invalid."""
    pos = np.where(valid[..., None], positions, 0.0)
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, 1:] & valid[:, :-1]
    next_ok[:, :-1] = valid[:, :-1] & valid[:, 1:]
    prev_pos = np.concatenate([pos[:, :1], pos[:, :-1]], axis=1)
    next_pos = np.concatenate([pos[:, 1:], pos[:, -1:]], axis=1)
    ahead = np.where(next_ok[..., None], next_pos, pos)
    behind = np.where(prev_ok[..., None], prev_pos, pos)
    span = (next_ok.astype(float) + prev_ok.astype(float)) * dt
    vel = (ahead - behind) / np.maximum(span, dt)[..., None]
    return np.where(valid[..., None], vel, np.nan)


def headings_from_velocities(velocities: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Headings (A, T): the velocity direction, carried from the nearest moving step when slower than
    MOVING_SPEED_MPS (earlier steps first), 0 for a track that never moves; NaN where invalid."""
    vel = np.nan_to_num(velocities)
    moving = valid & (np.linalg.norm(vel, axis=-1) > MOVING_SPEED_MPS)
    direction = np.arctan2(vel[..., 1], vel[..., 0])
    steps = np.arange(valid.shape[1])
    headings = np.zeros(valid.shape)
    for a in range(valid.shape[0]):
        moving_steps = steps[moving[a]]
        if len(moving_steps):
            before = np.searchsorted(moving_steps, steps, side="right") - 1
            nearest = moving_steps[np.maximum(before, 0)]
            nearest = np.where(before < 0, moving_steps[0], nearest)
            headings[a] = direction[a, nearest]
    return np.where(valid, headings, np.nan)


def _city(table: pa.Table, maps: dict[str, LaneMap], name: str) -> str:
    cities = set(table.column("CITY_NAME").to_pylist())
    if len(cities) != 1:
        raise SceneError(f"{name}: expected one CITY_NAME, got {sorted(map(str, cities))}")
    city = str(cities.pop())
    if city not in maps:
        raise SceneError(f"{name}: no vector map for city {city} (have {', '.join(sorted(maps)) or 'none'})")
    return city


def _tracks_on_grid(table: pa.Table, steps: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Track ids in order of appearance, the track of each row (R,), positions (A, T, 2) NaN where unseen;
    of two rows of a track on one step the later wins."""
    track_of_row = [str(t) for t in table.column("TRACK_ID").to_pylist()]
    agent_ids = list(dict.fromkeys(track_of_row))
    index_of = {t: i for i, t in enumerate(agent_ids)}
    row_agent = np.asarray([index_of[t] for t in track_of_row])
    xy = np.stack([table.column(c).to_numpy(zero_copy_only=False).astype(float) for c in ("X", "Y")], axis=1)
    num_steps = int(steps.max()) + 1
    key = row_agent * num_steps + steps
    _, last_of_reversed = np.unique(key[::-1], return_index=True)
    rows = len(key) - 1 - last_of_reversed
    positions = np.full((len(agent_ids), num_steps, 2), np.nan)
    positions[row_agent[rows], steps[rows]] = xy[rows]
    positions[~np.isfinite(positions).all(-1)] = np.nan
    return agent_ids, row_agent, positions


def load_av1(csv_path: Path, maps: dict[str, LaneMap]) -> Scene:
    """One forecasting CSV on the 10 Hz grid, with its city's lane map (see the module docstring)."""
    csv_path = Path(csv_path)
    name = str(csv_path)
    table = _read_csv(csv_path)
    city = _city(table, maps, name)
    times = table.column("TIMESTAMP").to_numpy(zero_copy_only=False).astype(float)
    if not np.isfinite(times).all():
        raise SceneError(f"{name}: TIMESTAMP has empty or non-finite values")
    agent_ids, row_agent, positions = _tracks_on_grid(table, np.round((times - times.min()) / DT_S).astype(int))
    valid = np.isfinite(positions).all(-1)
    velocities = finite_difference_velocities(positions, valid)
    types = table.column("OBJECT_TYPE").to_pylist()
    focal = sorted({int(row_agent[r]) for r, kind in enumerate(types) if kind == "AGENT"})
    if len(focal) != 1:
        raise SceneError(f"{name}: expected one AGENT track, found {len(focal)}")
    start_ns = round(float(times.min()) * 1e9)
    return Scene(
        scene_id=csv_path.stem,
        agent_ids=agent_ids,
        classes=["vehicle"] * len(agent_ids),
        positions=positions,
        headings=headings_from_velocities(velocities, valid),
        velocities=velocities,
        valid=valid,
        sizes=np.tile(np.asarray(SIZE_OF_TYPE["vehicle"], dtype=float), (len(agent_ids), 1)),
        lane_map=maps[city],
        focal=focal,
        timestamps_ns=start_ns + np.arange(positions.shape[1], dtype=np.int64) * round(DT_S * 1e9),
    )
