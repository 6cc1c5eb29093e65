"""INTERACTION drone recordings (release v1, `vehicle_tracks_NNN.csv`) with their Lanelet2 maps.

Layout (as `../shared/data/interaction`): `maps/<LOCATION>.osm` and `tracks/<LOCATION>/vehicle_tracks_NNN.csv`.
The map is projected with UTM about lat 0, lon 0 (`UtmProjection`), as the dataset's own tools do, and is
loaded once per location and process.

CSV columns `track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width`: one row per (track,
frame), frames at 10 Hz, metres in the map's frame, m/s, rad. Track ids are unique within one file only, so
an agent id is `<track_id>` within its scene (the scene id names the file). `vx`, `vy` and `psi_rad` are taken
as given. They are not causal: the velocity is a smoothed track's derivative (closest to the forward
difference of the positions) and `psi_rad` its direction; `tools/velocity_source.py` measures this and what
the model loses when fed backward differences instead (docs/RESULTS.md).
Every agent type is kept with its class (`car` -> "vehicle", anything else as its own class, a neighbour only).

Bad input, by rule (never a crash):
- a file that cannot be parsed, lacks a column, has a column this format does not know, or has no rows:
  SceneError naming the file (and the columns);
- a track whose frames are not strictly increasing (a repeated or backwards frame_id): the track is
  dropped, logged with the file and the CSV line of the first bad row;
- a row with a non-finite x, y, vx, vy or psi_rad: that step is invalid (the track keeps its other steps),
  counted in the log;
- a track none of whose points lies within OFF_MAP_M of a lane: dropped and logged (it is off the map).
"""

from __future__ import annotations

import logging
import re
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa

from edge_pred.data.csv_table import read_csv_table
from edge_pred.errors import SceneError
from edge_pred.maps import LaneMap
from edge_pred.scene import Scene

log = logging.getLogger(__name__)

COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width")
COLUMN_TYPES = {
    "track_id": pa.int64(),
    "frame_id": pa.int64(),
    "timestamp_ms": pa.int64(),
    "agent_type": pa.string(),
    **{c: pa.float64() for c in ("x", "y", "vx", "vy", "psi_rad", "length", "width")},
}
TRACK_FILE = re.compile(r"vehicle_tracks_(\d+)\.csv$")
CLASS_OF_TYPE = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle"}
OFF_MAP_M = 30.0  # a track never this close to a lane centerline is off the map
# The dataset's official validation files (its validation-set-list_INTERACTION-dataset_v1.txt) that
# ../shared/data/interaction holds; every other file is train.
OFFICIAL_VAL = {
    "DR_USA_Intersection_EP0": (5, 7),
    "DR_USA_Intersection_EP1": (2,),
    "DR_USA_Intersection_GL": (4, 9),
    "DR_USA_Intersection_MA": (4, 9),
    "DR_USA_Roundabout_EP": (0, 4),
    "DR_USA_Roundabout_FT": (3, 4, 10),
}


def location_of(csv_path: Path) -> str:
    """The location of a recording: the name of its tracks folder (`DR_USA_Intersection_EP0`)."""
    return Path(csv_path).parent.name


def is_official_val(csv_path: Path) -> bool:
    """Whether a recording is one of the dataset's official validation files (OFFICIAL_VAL)."""
    match = TRACK_FILE.search(Path(csv_path).name)
    return bool(match) and int(match.group(1)) in OFFICIAL_VAL.get(location_of(csv_path), ())


def find_recordings(path: Path) -> list[Path]:
    """The track CSVs a path names: the dataset root (with `tracks/`), one location's folder, or one CSV."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"no such file or folder: {path}")
    files = sorted(f for f in path.rglob("*.csv") if TRACK_FILE.search(f.name))
    if not files:
        raise SceneError(f"{path}: no vehicle_tracks_NNN.csv recordings")
    return files


def map_path_of(csv_path: Path) -> Path:
    """`<root>/tracks/<LOCATION>/x.csv` -> `<root>/maps/<LOCATION>.osm`."""
    csv_path = Path(csv_path).resolve()
    return csv_path.parent.parent.parent / "maps" / f"{location_of(csv_path)}.osm"


@lru_cache(maxsize=8)
def location_map(map_path: Path) -> LaneMap:
    """The Lanelet2 map of a location, projected with UTM about (0, 0); loaded once per process."""
    from edge_pred.data.lanelet2 import UtmProjection, load_lanelet2_map

    if not map_path.is_file():
        raise SceneError(f"{map_path}: no Lanelet2 map for this location")
    return load_lanelet2_map(map_path, UtmProjection(0.0, 0.0))


def read_tracks(path: Path) -> pa.Table:
    """The CSV as a typed table (SceneError naming the file on a malformed one)."""
    try:
        header = path.open(encoding="utf-8").readline().strip().split(",")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: not a readable INTERACTION track file ({exc})") from None
    unknown = [c for c in header if c not in COLUMNS]
    if unknown:
        raise SceneError(f"{path}: unknown column(s) {', '.join(unknown)}; expected {','.join(COLUMNS)}")
    return read_csv_table(path, COLUMNS, COLUMN_TYPES, "INTERACTION track file")


def _column(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False)


def _monotonic_tracks(name: str, track: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Rows (R,) bool of the tracks whose frames strictly increase; the others are logged and dropped.

    Rows of a track need not be contiguous; the order within a track is the file's."""
    order = np.argsort(track, kind="stable")
    same = track[order][1:] == track[order][:-1]
    bad_step = same & (np.diff(frame[order]) <= 0)
    bad_tracks = np.unique(track[order][1:][bad_step])
    for t in bad_tracks:
        first_bad = order[1:][bad_step & (track[order][1:] == t)][0]
        log.warning("%s: line %d: track %d has a frame_id that does not increase; track dropped", name, first_bad + 2, t)
    return ~np.isin(track, bad_tracks)


def load_interaction(csv_path: Path, lane_map: LaneMap | None = None) -> Scene:
    """One recording on the 10 Hz grid of its frame ids, with its location's map (see the module docstring)."""
    csv_path = Path(csv_path)
    name = str(csv_path)
    table = read_tracks(csv_path)
    lane_map = lane_map if lane_map is not None else location_map(map_path_of(csv_path))
    track, frame = _column(table, "track_id").astype(np.int64), _column(table, "frame_id").astype(np.int64)
    keep = _monotonic_tracks(name, track, frame)
    values = {c: _column(table, c).astype(float) for c in ("x", "y", "vx", "vy", "psi_rad", "length", "width")}
    finite = np.isfinite(np.stack([values[c] for c in ("x", "y", "vx", "vy", "psi_rad")], axis=1)).all(axis=1)
    if (~finite & keep).any():
        log.warning("%s: %d row(s) with a non-finite value (first at line %d): invalid steps", name,
                    int((~finite & keep).sum()), int(np.flatnonzero(~finite & keep)[0]) + 2)
    if not keep.any():
        raise SceneError(f"{name}: no usable track")
    ids, agent_of_row = np.unique(track[keep], return_inverse=True)
    step = frame[keep] - frame[keep].min()
    rows = np.flatnonzero(keep)
    count, steps = len(ids), int(step.max()) + 1
    valid = np.zeros((count, steps), dtype=bool)
    valid[agent_of_row, step] = finite[rows]
    positions = np.full((count, steps, 2), np.nan)
    velocities = np.full((count, steps, 2), np.nan)
    headings = np.full((count, steps), np.nan)
    ok = finite[rows]
    a, s, r = agent_of_row[ok], step[ok], rows[ok]
    positions[a, s] = np.stack([values["x"][r], values["y"][r]], axis=1)
    velocities[a, s] = np.stack([values["vx"][r], values["vy"][r]], axis=1)
    headings[a, s] = values["psi_rad"][r]
    sizes = np.zeros((count, 2))
    sizes[agent_of_row, 0], sizes[agent_of_row, 1] = values["length"][rows], values["width"][rows]
    agent_type = _column(table, "agent_type")[rows]
    classes = [""] * count
    for i, kind in zip(agent_of_row.tolist(), agent_type.tolist()):
        classes[i] = CLASS_OF_TYPE.get(str(kind), str(kind))
    on_map = _on_map(lane_map, positions, valid)
    for i in np.flatnonzero(~on_map):
        log.warning("%s: track %d lies off the map (no point within %.0f m of a lane); dropped", name, ids[i], OFF_MAP_M)
    return Scene(
        scene_id=f"{location_of(csv_path)}/{csv_path.stem}",
        agent_ids=[str(t) for t in ids[on_map]],
        classes=[c for c, m in zip(classes, on_map) if m],
        positions=positions[on_map],
        headings=headings[on_map],
        velocities=velocities[on_map],
        valid=valid[on_map],
        sizes=sizes[on_map],
        lane_map=lane_map,
        timestamps_ns=None,
    )


def _on_map(lane_map: LaneMap, positions: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(A,) bool: the agent has a valid point within OFF_MAP_M of a lane (checked at its first and last)."""
    first = np.where(valid.any(1), np.argmax(valid, axis=1), 0)
    last = np.where(valid.any(1), valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1), 0)
    ends = np.stack([positions[np.arange(len(first)), first], positions[np.arange(len(last)), last]], axis=1)
    near = lane_map.near_any_lane(np.nan_to_num(ends.reshape(-1, 2), nan=1e12), OFF_MAP_M).reshape(-1, 2)
    return valid.any(1) & near.any(1)
