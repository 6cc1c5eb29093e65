"""Samples and labels: 50-step windows of a scene, the ground-truth lane and the non-straight tag.

A *frame* is one instant t0 of a scene (t0 = OBS_STEPS - 1, OBS_STEPS - 1 + stride, ...). Every agent
observed at t0 is in the frame (as a neighbour at least); the *targets* are those observed over the whole
50-step window (20 past steps ending at t0, 30 future steps) and of a class in TARGET_CLASSES, "vehicle"
(pedestrians, cyclists and static objects of AV1/AV2 stay neighbours), or only the focal ones with
agents="focal". A model's manifest records both (classes, min_history = OBS_STEPS) and serve sends every
other object to the constant-velocity fallback, so that the model only sees what it was trained on.

Ground-truth lane: the candidate whose centerline is closest to the true future, by the mean distance of
the 30 future positions to the candidate polyline; -1 when the agent has no candidate.

Non-straight (NS): a turn, |heading(t0 + 30) - heading(t0)| > 25 degrees, or a lane change, the signed
lateral offset from the agent's best-ranked candidate lane changes by more than 1.5 m between t0 and the
last future step.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import shapely

from edge_pred.contract import LANE_HORIZON_S, MAX_LANES, OBS_STEPS, PRED_STEPS, TARGET_CLASSES
from edge_pred.features import AgentHistory, FeatureBatch, build_features, lookup_lanes, to_agent_frame
from edge_pred.maps import FrameLanes, project_onto_polyline, wrap_angle
from edge_pred.scene import Scene

TURN_THRESHOLD_RAD = math.radians(25.0)
LANE_CHANGE_THRESHOLD_M = 1.5


@dataclass
class LabelledSample:
    """One training/evaluation sample: model inputs for all agents at t0 and labels for the targets.

    future: (A, PRED_STEPS, 2) float32 agent frame, zero for non-targets
    future_world: (A, PRED_STEPS, 2) float64 map frame
    is_target: (A,) bool; target_lane: (A,) int64, -1 when none; non_straight: (A,) bool
    candidates: the agents' lane candidates (None for a frame read back from a shard: `edge_pred.data.shards`)
    """

    scene_id: str
    t0: int
    features: FeatureBatch
    future: np.ndarray
    future_world: np.ndarray
    is_target: np.ndarray
    target_lane: np.ndarray
    non_straight: np.ndarray
    candidates: FrameLanes | None


def frame_history(scene: Scene, t0: int, agents: np.ndarray) -> AgentHistory:
    """The OBS_STEPS history ending at t0 of the given agent indices."""
    window = slice(t0 - OBS_STEPS + 1, t0 + 1)
    return AgentHistory(
        agent_ids=[scene.agent_ids[i] for i in agents],
        positions=scene.positions[agents, window],
        velocities=scene.velocities[agents, window],
        headings=scene.headings[agents, window],
        valid=scene.valid[agents, window],
    )


def target_lane_index(polylines: np.ndarray, future_world: np.ndarray) -> int:
    """Index of the candidate nearest the true future (mean point-to-centerline distance) among an agent's
    candidate centerlines (C, P, 2), best-ranked first; -1 if none."""
    if not len(polylines):
        return -1
    lines = shapely.linestrings(polylines)
    distances = shapely.distance(lines[:, None], shapely.points(future_world)[None, :])  # (C, PRED_STEPS)
    return int(np.argmin(distances.mean(axis=1)))


def is_non_straight(polylines: np.ndarray, positions: np.ndarray, headings: np.ndarray) -> bool:
    """The NS rule of this module's docstring, for an agent's candidate centerlines (C, P, 2), best-ranked
    first; positions (1 + PRED_STEPS, 2) and headings from t0 on."""
    if abs(float(wrap_angle(headings[-1] - headings[0]))) > TURN_THRESHOLD_RAD:
        return True
    if not len(polylines):
        return False
    line = polylines[0]
    cumlen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    start = project_onto_polyline(line, cumlen, positions[0]).lateral_offset
    end = project_onto_polyline(line, cumlen, positions[-1]).lateral_offset
    return abs(end - start) > LANE_CHANGE_THRESHOLD_M


def extract_frame(
    scene: Scene, t0: int, agents: str = "all", max_lanes: int = MAX_LANES, lane_horizon_s: float = LANE_HORIZON_S
) -> LabelledSample | None:
    """The frame at t0, or None when it has no target; candidate lanes as `lookup_lanes` finds them."""
    present = np.flatnonzero(scene.valid[:, t0])
    full = scene.valid[present, t0 - OBS_STEPS + 1 : t0 + PRED_STEPS + 1].all(axis=1)
    full &= np.isin(np.asarray(scene.classes)[present], TARGET_CLASSES)
    if agents == "focal":
        full &= np.isin(present, scene.focal)
    if not full.any():
        return None
    history = frame_history(scene, t0, present)
    candidates = lookup_lanes(history, scene.lane_map, full, max_lanes, lane_horizon_s)
    features = build_features(history, candidates, max_lanes)
    future_world = np.nan_to_num(scene.positions[present, t0 + 1 : t0 + PRED_STEPS + 1])
    target_lane = np.full(len(present), -1, dtype=np.int64)
    non_straight = np.zeros(len(present), dtype=bool)
    bounds = candidates.agent_start()
    for i in np.flatnonzero(full):
        lines = candidates.polyline[bounds[i] : bounds[i + 1]]
        target_lane[i] = target_lane_index(lines, future_world[i])
        track = slice(t0, t0 + PRED_STEPS + 1)
        non_straight[i] = is_non_straight(lines, scene.positions[present[i], track], scene.headings[present[i], track])
    future = np.where(full[:, None, None], to_agent_frame(future_world, features.origin, features.yaw), 0.0)
    return LabelledSample(
        scene_id=scene.scene_id,
        t0=t0,
        features=features,
        future=future.astype(np.float32),
        future_world=future_world,
        is_target=full,
        target_lane=target_lane,
        non_straight=non_straight,
        candidates=candidates,
    )


def extract_frames(
    scene: Scene, stride: int = 5, agents: str = "all", max_lanes: int = MAX_LANES, lane_horizon_s: float = LANE_HORIZON_S
) -> Iterator[LabelledSample]:
    """Every frame of a scene with at least one target, t0 advancing by `stride` steps."""
    if agents not in ("all", "focal"):
        raise ValueError(f"agents must be 'all' or 'focal', got {agents!r}")
    for t0 in range(OBS_STEPS - 1, scene.num_steps - PRED_STEPS, stride):
        frame = extract_frame(scene, t0, agents, max_lanes, lane_horizon_s)
        if frame is not None:
            yield frame

