"""Argoverse 1 motion forecasting: sequence CSVs plus the city vector maps (XML).

CSV (one 5 s sequence per file, `<id>.csv`), columns `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`:
    TIMESTAMP in seconds (float, about 10 Hz with jitter), TRACK_ID a string (UUID-like), OBJECT_TYPE one
    of AV (the recording car), AGENT (the focal track) and OTHERS, X and Y in metres in the city frame,
    CITY_NAME (PIT or MIA). Timestamps are snapped to the 0.1 s grid from the first one; when two rows
    of a track land on the same step the later row wins. Rows with non-finite X or Y are invalid steps.
    The CSV has no velocity, heading or size. Both are derived causally, from positions up to the step
    itself and never a later one, as serve knows them (a position at t + 1 never changes anything at t):
    - velocity: the backward difference v[t] = (p[t] - p[s]) / ((t - s) x DT_S), s the latest observed
      step before t within the last OBS_STEPS - 1 steps (s = t - 1 without a gap): the rule by which
      serve's tracks derive a velocity a perception frame leaves out (`edge_pred.runtime.tracks`). At a
      track's first observed step (and after a longer gap) there is no such s: the velocity is NaN there,
      which the model input reads as zero, as serve's for an object's first observation without vx / vy.
    - heading: the velocity direction at the latest step up to t that moves (> 0.5 m/s), so a (nearly)
      still track keeps the heading it last drove with; 0 until the track first moves (and for a track
      that never moves).
    Every track is a vehicle of 4.5 x 1.9 m.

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

from edge_pred.contract import DT_S, OBS_STEPS
from edge_pred.data.av2 import SIZE_OF_TYPE, with_consistent_topology
from edge_pred.data.csv_table import read_csv_table
from edge_pred.errors import SceneError
from edge_pred.maps import Lane, LaneMap
from edge_pred.scene import Scene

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
    return read_csv_table(path, CSV_COLUMNS, CSV_TYPES, "forecasting CSV")


def latest_before(valid: np.ndarray) -> np.ndarray:
    """(A, T) int: per step, the latest step before it where valid is True, -1 where there is none."""
    steps = np.where(valid, np.arange(valid.shape[1]), -1)
    latest = np.maximum.accumulate(steps, axis=1)
    return np.concatenate([np.full((valid.shape[0], 1), -1), latest[:, :-1]], axis=1)


def backward_difference_velocities(positions: np.ndarray, valid: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """Velocities (A, T, 2) of positions (A, T, 2) by the causal rule of the module docstring: the backward
    difference to the latest observed step within OBS_STEPS - 1 steps before, NaN where there is none or the
    step is invalid."""
    previous = latest_before(valid)
    steps = np.arange(valid.shape[1])
    has_previous = valid & (previous >= 0) & (steps - previous < OBS_STEPS)
    rows = np.arange(valid.shape[0])[:, None]
    behind = positions[rows, np.maximum(previous, 0)]
    gap = np.maximum(steps - previous, 1)[..., None] * dt
    return np.where(has_previous[..., None], (positions - behind) / gap, np.nan)


def headings_from_velocities(velocities: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Headings (A, T) by the causal rule of the module docstring: the direction of the velocity at the latest
    step up to each one that is faster than MOVING_SPEED_MPS, 0 before the first such step; NaN where invalid."""
    vel = np.nan_to_num(velocities)
    moving = valid & (np.linalg.norm(vel, axis=-1) > MOVING_SPEED_MPS)
    latest = np.maximum.accumulate(np.where(moving, np.arange(valid.shape[1]), -1), axis=1)
    direction = np.arctan2(vel[..., 1], vel[..., 0])
    headings = np.where(latest >= 0, np.take_along_axis(direction, np.maximum(latest, 0), axis=1), 0.0)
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
    velocities = backward_difference_velocities(positions, valid)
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
