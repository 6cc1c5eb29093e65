"""Lane map files the runtime loads once at start: CommonRoad XML, Argoverse 2 map JSON, Lanelet2 OSM
(`.osm`, lat/lon projected by the given projection: see edge_pred.data.lanelet2), or this project's own
JSON format (`edge_pred.LaneMap/1`, written by `edge-pred sim --write-map`):

    {"schema": "edge_pred.LaneMap/1", "name": "...",
     "lanes": [{"id": "12", "centerline": [[x, y], ...], "left": [[x, y], ...] | null, "right": ... | null,
                "successors": ["13"], "predecessors": [], "left_neighbour": "11" | null, "right_neighbour": null}]}

Coordinates in metres in the frame of the perception frames.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edge_pred.errors import MapError, SceneError
from edge_pred.maps import Lane, LaneMap

if TYPE_CHECKING:
    from edge_pred.data.lanelet2 import Projection

LANE_MAP_SCHEMA = "edge_pred.LaneMap/1"


def _points(value: object, where: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise MapError(f"{where}: expected a list of [x, y] points, got shape {arr.shape}")
    return arr


def lane_map_from_json(raw: dict, name: str) -> LaneMap:
    """An `edge_pred.LaneMap/1` object to a LaneMap (MapError naming the lane on bad content)."""
    try:
        lanes = [
            Lane(
                lane_id=str(item["id"]),
                centerline=_points(item["centerline"], f"{name}: lane {item['id']} centerline"),
                left=_points(item.get("left"), f"{name}: lane {item['id']} left"),
                right=_points(item.get("right"), f"{name}: lane {item['id']} right"),
                successors=[str(s) for s in item.get("successors", [])],
                predecessors=[str(s) for s in item.get("predecessors", [])],
                left_neighbour=item.get("left_neighbour"),
                right_neighbour=item.get("right_neighbour"),
            )
            for item in raw["lanes"]
        ]
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, MapError):
            raise
        raise MapError(f"{name}: not an {LANE_MAP_SCHEMA} map ({exc!r})") from None
    return LaneMap(lanes, name=str(raw.get("name", name)))


def lane_map_to_json(lane_map: LaneMap) -> dict:
    """The `edge_pred.LaneMap/1` object of a LaneMap (full float precision: the same lanes, bit for bit)."""
    points = lambda arr: None if arr is None else arr.tolist()
    return {
        "schema": LANE_MAP_SCHEMA,
        "name": lane_map.name,
        "lanes": [
            {"id": lane.lane_id, "centerline": points(lane.centerline), "left": points(lane.left),
             "right": points(lane.right), "successors": lane.successors, "predecessors": lane.predecessors,
             "left_neighbour": lane.left_neighbour, "right_neighbour": lane.right_neighbour}
            for lane in lane_map.lanes.values()
        ],
    }


def save_map(lane_map: LaneMap, path: Path) -> None:
    path.write_text(json.dumps(lane_map_to_json(lane_map), separators=(",", ":")) + "\n")


def load_map(path: str | Path, projection: Projection | None = None) -> LaneMap:
    """The lane map in a file, by its format; MapError (or SceneError) with the file name when unusable.
    projection: lat/lon to the map frame for a Lanelet2 `.osm` file (default UtmProjection(0, 0), serve.toml's
    default); the other formats are in metres already and ignore it."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"no map file {path}")
    if path.suffix.lower() == ".osm":
        from edge_pred.data.lanelet2 import UtmProjection, load_lanelet2_map

        return load_lanelet2_map(path, UtmProjection() if projection is None else projection)
    if path.suffix.lower() == ".xml":
        from edge_pred.data.commonroad import parse_lanelets

        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise MapError(f"{path}: not a readable XML file ({exc})") from None
        try:
            return parse_lanelets(root, path.stem)
        except SceneError as exc:
            raise MapError(str(exc)) from None
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: not a JSON file ({exc})") from None
    if isinstance(raw, dict) and raw.get("schema") == LANE_MAP_SCHEMA:
        return lane_map_from_json(raw, path.stem)
    from edge_pred.data.av2 import parse_av2_map

    return parse_av2_map(path)
