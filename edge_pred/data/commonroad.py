"""CommonRoad 2020a XML scenes (the NGSIM files): lanelets to a LaneMap, dynamic obstacles to tracks."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from edge_pred.errors import MapError, SceneError
from edge_pred.maps import Lane, LaneMap
from edge_pred.scene import Scene

VEHICLE_TYPES = {"car", "truck", "bus", "motorcycle", "priorityVehicle", "taxi"}


def _points(element: ET.Element | None, where: str) -> np.ndarray:
    if element is None:
        raise SceneError(f"{where}: missing boundary")
    try:
        pts = [(float(p.findtext("x")), float(p.findtext("y"))) for p in element.findall("point")]
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{where}: bad point coordinate ({exc})") from None
    if len(pts) < 2:
        raise SceneError(f"{where}: a boundary needs at least 2 points, got {len(pts)}")
    return np.asarray(pts, dtype=float)


def _neighbour(lanelet: ET.Element, tag: str) -> str | None:
    adj = lanelet.find(tag)
    if adj is None or adj.get("drivingDir", "same") != "same":
        return None
    return adj.get("ref")


def parse_lanelets(root: ET.Element, name: str) -> LaneMap:
    """Lanelets to lanes: centerline = pointwise mean of the bounds, same-direction neighbours only."""
    lanes = []
    for lanelet in root.findall("lanelet"):
        lane_id = lanelet.get("id")
        where = f"{name}: lanelet {lane_id}"
        left = _points(lanelet.find("leftBound"), where + " leftBound")
        right = _points(lanelet.find("rightBound"), where + " rightBound")
        if len(left) != len(right):
            raise SceneError(f"{where}: left and right bounds differ in length ({len(left)} vs {len(right)})")
        lanes.append(
            Lane(
                lane_id=str(lane_id),
                centerline=(left + right) / 2.0,
                left=left,
                right=right,
                successors=[e.get("ref") for e in lanelet.findall("successor")],
                predecessors=[e.get("ref") for e in lanelet.findall("predecessor")],
                left_neighbour=_neighbour(lanelet, "adjacentLeft"),
                right_neighbour=_neighbour(lanelet, "adjacentRight"),
            )
        )
    if not lanes:
        raise SceneError(f"{name}: the map has no lanelets")
    try:
        return LaneMap(lanes, name=name)
    except MapError as exc:
        raise SceneError(str(exc)) from None


def _state_values(state: ET.Element) -> tuple[int, float, float, float, float]:
    step = int(state.findtext("time/exact"))
    x = float(state.findtext("position/point/x"))
    y = float(state.findtext("position/point/y"))
    heading = float(state.findtext("orientation/exact"))
    speed_text = state.findtext("velocity/exact")
    speed = float(speed_text) if speed_text is not None else math.nan
    return step, x, y, heading, speed


def _obstacle_states(obstacle: ET.Element, where: str) -> list[tuple[int, float, float, float, float]]:
    states = [obstacle.find("initialState")] + obstacle.findall("trajectory/state")
    if states[0] is None:
        raise SceneError(f"{where}: missing initialState")
    try:
        return [_state_values(s) for s in states]
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{where}: a state lacks time, position or orientation ({exc})") from None


def load_commonroad(path: Path) -> Scene:
    """Read one CommonRoad 2020a XML file. Steps with non-finite values are marked invalid."""
    name = str(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise SceneError(f"{name}: not a readable XML file ({exc})") from None
    lane_map = parse_lanelets(root, name)
    tracks = []
    for obstacle in root.findall("dynamicObstacle"):
        kind = (obstacle.findtext("type") or "").strip()
        if kind not in VEHICLE_TYPES:
            continue
        where = f"{name}: dynamicObstacle {obstacle.get('id')}"
        length = float(obstacle.findtext("shape/rectangle/length") or 4.5)
        width = float(obstacle.findtext("shape/rectangle/width") or 1.8)
        tracks.append((str(obstacle.get("id")), kind, length, width, _obstacle_states(obstacle, where)))
    if not tracks:
        raise SceneError(f"{name}: no vehicle obstacles")
    num_steps = 1 + max(s[0] for t in tracks for s in t[4])
    count = len(tracks)
    positions = np.full((count, num_steps, 2), np.nan)
    headings = np.full((count, num_steps), np.nan)
    speeds = np.full((count, num_steps), np.nan)
    for i, (_, _, _, _, states) in enumerate(tracks):
        arr = np.asarray(states, dtype=float)
        steps = arr[:, 0].astype(int)
        if (steps < 0).any():
            raise SceneError(f"{name}: dynamicObstacle {tracks[i][0]} has a negative time step")
        positions[i, steps] = arr[:, 1:3]
        headings[i, steps] = arr[:, 3]
        speeds[i, steps] = arr[:, 4]
    valid = np.isfinite(positions).all(-1) & np.isfinite(headings)
    speeds = np.where(np.isfinite(speeds), speeds, 0.0)
    velocities = np.stack([speeds * np.cos(headings), speeds * np.sin(headings)], axis=-1)
    return Scene(
        scene_id=path.stem,
        agent_ids=[t[0] for t in tracks],
        classes=["vehicle"] * count,
        positions=positions,
        headings=headings,
        velocities=np.where(valid[..., None], velocities, np.nan),
        valid=valid,
        sizes=np.asarray([[t[2], t[3]] for t in tracks], dtype=float),
        lane_map=lane_map,
    )
