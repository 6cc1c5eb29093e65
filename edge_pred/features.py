"""The model input contract: agent-centric histories, candidate lanes and neighbours, padded and masked.

Every agent is expressed in its own frame: origin at its last observed position, x along its last
heading. Training, evaluation, serve and replay all build model inputs through `build_features`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge_pred.contract import LANE_HORIZON_S, LANE_POINTS, MAX_LANES, MAX_NEIGHBOURS, MODEL_INPUTS, NEIGHBOUR_RADIUS_M, OBS_STEPS
from edge_pred.kernels.agents import agent_inputs
from edge_pred.maps import CANDIDATE_POINTS, FrameLanes, LaneMap


@dataclass
class AgentHistory:
    """The observed past of the A agents present at one instant, map frame, last column = now.

    positions: (A, OBS_STEPS, 2) float64, NaN where unobserved
    velocities: (A, OBS_STEPS, 2) float64
    headings: (A, OBS_STEPS) float64
    valid: (A, OBS_STEPS) bool; valid[:, -1] must be True
    fallback_velocities: (A, OBS_STEPS, 2) float64 the constant-velocity fallback's, where they differ from
        the model's (serve, for a model trained on derived velocities: `edge_pred.runtime.tracks`); else None
    """

    agent_ids: list[str]
    positions: np.ndarray
    velocities: np.ndarray
    headings: np.ndarray
    valid: np.ndarray
    fallback_velocities: np.ndarray | None = None

    def __post_init__(self) -> None:
        # np.count_nonzero, not .all(): numpy's reduction machinery costs the tracks stage 20 us a frame, run cold
        if self.positions.shape[1:] != (OBS_STEPS, 2) or np.count_nonzero(self.valid[:, -1]) < len(self.valid):
            raise ValueError("AgentHistory needs (A, OBS_STEPS, 2) positions observed at the last step")

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    def subset(self, rows: np.ndarray) -> AgentHistory:
        """The history of the given rows (indices into the A agents), in that order; itself, not a copy, when
        they are all of its rows in order (serve's model rows whenever a frame is within the agent cap)."""
        if len(rows) == self.num_agents and (rows == np.arange(self.num_agents)).all():
            return self
        return AgentHistory(
            agent_ids=[self.agent_ids[i] for i in np.asarray(rows).tolist()],
            positions=self.positions[rows],
            velocities=self.velocities[rows],
            headings=self.headings[rows],
            valid=self.valid[rows],
            fallback_velocities=None if self.fallback_velocities is None else self.fallback_velocities[rows],
        )


@dataclass
class FeatureBatch:
    """Model inputs for A agents (several frames may be concatenated), plus what maps outputs back.

    hist_pos, hist_vel: (A, OBS_STEPS, 2) float32, own agent frame, right-padded (valid steps first)
    hist_len: (A,) int64, number of valid history steps (>= 1)
    lanes: (A, L, LANE_POINTS, 2) float32, candidate lane centerlines in the agent frame
    lane_mask: (A, L) bool
    nbr_idx: (A, M) int64 indices into the A agents (self where padded)
    nbr_rel: (A, M, 4) float32, neighbour's (x, y, cos, sin) of its pose in the target's frame
    nbr_mask: (A, M) bool
    origin: (A, 2) float64 map-frame position of each agent frame; yaw: (A,) float64 its heading
    first_lane: (A, L) int64, the first lane of each candidate, an index into lane_names (-1 where none)
    lane_names: the lane ids first_lane indexes (the map's)
    """

    hist_pos: np.ndarray
    hist_vel: np.ndarray
    hist_len: np.ndarray
    lanes: np.ndarray
    lane_mask: np.ndarray
    nbr_idx: np.ndarray
    nbr_rel: np.ndarray
    nbr_mask: np.ndarray
    origin: np.ndarray
    yaw: np.ndarray
    first_lane: np.ndarray
    lane_names: list[str]

    @property
    def num_agents(self) -> int:
        return int(self.hist_len.shape[0])

    def candidate_lane_ids(self, row: int) -> list[str]:
        """The first lane id of each candidate of one agent, best first."""
        return [self.lane_names[i] for i in self.first_lane[row].tolist() if i >= 0]

    def model_inputs(self) -> dict[str, np.ndarray]:
        """The arrays the network takes, by input name."""
        return {name: getattr(self, name) for name in MODEL_INPUTS}


def to_agent_frame(xy: np.ndarray, origin: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Map-frame points (A, ..., 2) into each agent's frame given origin (A, 2) and yaw (A,)."""
    shape = (-1,) + (1,) * (xy.ndim - 2)
    return _rotate(xy - origin.reshape(shape + (2,)), np.cos(yaw).reshape(shape), np.sin(yaw).reshape(shape))


def _rotate(d: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Vectors d (..., 2) rotated by minus the angles whose cosines and sines are c and s (broadcast)."""
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def from_agent_frame(xy: np.ndarray, origin: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Inverse of to_agent_frame: agent-frame points (A, ..., 2) back to the map frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    shape = (-1,) + (1,) * (xy.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    x = c * xy[..., 0] - s * xy[..., 1]
    y = s * xy[..., 0] + c * xy[..., 1]
    return np.stack([x, y], axis=-1) + origin.reshape(shape + (2,))


def agent_yaw(history: AgentHistory) -> np.ndarray:
    """Heading at the last step; where it is missing, the direction of the last velocity."""
    return last_yaw(history.headings[:, -1], history.velocities[:, -1])


def last_yaw(headings: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """`agent_yaw` of the last step's headings (A,) and velocities (A, 2): a new array. A missing heading's
    direction comes from libm's atan2 (`math.atan2`), as in the kernels (`kernels.agents.frame_poses`,
    `kernels.lanes.last_poses`): numpy's float64 arctan2 may be another implementation (SVML on AVX-512)."""
    yaw = headings.copy()
    missing = np.flatnonzero(~np.isfinite(yaw))
    if len(missing):
        vx, vy = np.nan_to_num(np.ascontiguousarray(velocities[missing].T))
        yaw[missing] = [math.atan2(y, x) for x, y in zip(vx.tolist(), vy.tolist())]
    return yaw


def lookup_lanes(
    history: AgentHistory, lane_map: LaneMap, wanted: np.ndarray, max_lanes: int = MAX_LANES,
    horizon_s: float = LANE_HORIZON_S,
) -> FrameLanes:
    """Candidate lanes at each wanted agent's last pose (none for the others), agents as history's rows, each
    reaching ahead over horizon_s at the agent's speed (`LaneMap.candidate_lanes_batch`)."""
    rows = np.where(wanted, np.arange(history.num_agents), -1)
    return lookup_lanes_of_rows(history, lane_map, rows, max_lanes, horizon_s)


def lookup_lanes_of_rows(
    history: AgentHistory, lane_map: LaneMap, rows: np.ndarray, max_lanes: int = MAX_LANES,
    horizon_s: float = LANE_HORIZON_S,
) -> FrameLanes:
    """lookup_lanes of agents k = 0 to R - 1 at history's rows rows[k] (R,) (-1: none), in one kernel call
    (`LaneMap.candidate_lanes_at_last_poses`: agent_yaw's heading, the last velocity's norm)."""
    positions, velocities, headings = (np.ascontiguousarray(v, dtype=float)
                                       for v in (history.positions, history.velocities, history.headings))
    return lane_map.candidate_lanes_at_last_poses(positions, velocities, headings, rows.astype(np.int64, copy=False),
                                                  max_lanes, horizon_s)


def build_features(
    history: AgentHistory,
    candidates: FrameLanes | None,
    max_lanes: int = MAX_LANES,
    max_neighbours: int = MAX_NEIGHBOURS,
) -> FeatureBatch:
    """Model inputs for one frame from its history and its agents' candidate lanes (None: no lanes), the first
    max_lanes of each agent, and the nearest max_neighbours others (0: none, the constant-velocity fallback's)."""
    return _features(history, np.arange(history.num_agents), history.velocities, candidates, max_lanes, max_neighbours)


def own_history_features(history: AgentHistory, rows: np.ndarray, velocities: np.ndarray) -> FeatureBatch:
    """`build_features` of the given rows of history with these velocities (A, OBS_STEPS, 2) in place of its
    own, without lanes or neighbours (candidates None, max_neighbours 0: the constant-velocity fallback's
    inputs), built from the rows' arrays alone: no `AgentHistory.subset`, no lane or neighbour search, the rows'
    histories read where they are (int64 rows)."""
    return _features(history, rows, velocities, None, MAX_LANES, 0)


# agent_inputs' candidate arrays (polyline, agent, slot, lane_index, lane_start) for a frame without lanes
_NO_LANES = (np.empty((0, CANDIDATE_POINTS, 2)),) + tuple(np.empty(0, dtype=np.int64) for _ in range(4))


def _features(history: AgentHistory, rows: np.ndarray, velocities: np.ndarray, candidates: FrameLanes | None, max_lanes: int,
              max_neighbours: int) -> FeatureBatch:
    """build_features of history's rows (R,) int64 (candidates' agents are the rows' order) with these velocities,
    in one kernel call (`agent_inputs`)."""
    count = len(rows)
    slots = min(max(1, min(max_neighbours, count - 1)), count)
    lanes = _NO_LANES if candidates is None else (
        candidates.polyline, candidates.agent, candidates.slot, candidates.lane_index, candidates.lane_start)
    origin, yaw, nbr_idx, nbr_mask, hist_pos, hist_vel, hist_len, lane_xy, lane_mask, first_lane, nbr_rel = agent_inputs(
        np.asarray(history.positions, dtype=float), np.asarray(velocities, dtype=float),
        np.asarray(history.headings, dtype=float), np.ascontiguousarray(history.valid), rows, slots, max_neighbours > 0,
        NEIGHBOUR_RADIUS_M, *lanes, max_lanes, LANE_POINTS)  # views: no copies
    return FeatureBatch(
        hist_pos=hist_pos,
        hist_vel=hist_vel,
        hist_len=hist_len,
        lanes=lane_xy,
        lane_mask=lane_mask,
        nbr_idx=nbr_idx,
        nbr_rel=nbr_rel,
        nbr_mask=nbr_mask,
        origin=origin,
        yaw=yaw,
        first_lane=first_lane,
        lane_names=[] if candidates is None else candidates.lane_names,
    )


def _pad_axis1(arr: np.ndarray, width: int) -> np.ndarray:
    pad = [(0, 0)] * arr.ndim
    pad[1] = (0, width - arr.shape[1])
    return np.pad(arr, pad)


def concat_batches(batches: list[FeatureBatch]) -> FeatureBatch:
    """Concatenate frames along the agent axis, padding lanes and neighbours to the widest."""
    lanes_w = max(b.lanes.shape[1] for b in batches)
    nbr_w = max(b.nbr_idx.shape[1] for b in batches)
    offsets = np.cumsum([0] + [b.num_agents for b in batches[:-1]])
    first_lane, lane_names = _joined_lanes(batches, lanes_w)
    nbr_idx = []
    for b, off in zip(batches, offsets):
        idx = b.nbr_idx + off
        self_idx = np.arange(b.num_agents)[:, None] + off
        nbr_idx.append(np.concatenate([idx, np.repeat(self_idx, nbr_w - idx.shape[1], axis=1)], axis=1))
    return FeatureBatch(
        hist_pos=np.concatenate([b.hist_pos for b in batches]),
        hist_vel=np.concatenate([b.hist_vel for b in batches]),
        hist_len=np.concatenate([b.hist_len for b in batches]),
        lanes=np.concatenate([_pad_axis1(b.lanes, lanes_w) for b in batches]),
        lane_mask=np.concatenate([_pad_axis1(b.lane_mask, lanes_w) for b in batches]),
        nbr_idx=np.concatenate(nbr_idx).astype(np.int64),
        nbr_rel=np.concatenate([_pad_axis1(b.nbr_rel, nbr_w) for b in batches]),
        nbr_mask=np.concatenate([_pad_axis1(b.nbr_mask, nbr_w) for b in batches]),
        origin=np.concatenate([b.origin for b in batches]),
        yaw=np.concatenate([b.yaw for b in batches]),
        first_lane=first_lane,
        lane_names=lane_names,
    )


def _joined_lanes(batches: list[FeatureBatch], width: int) -> tuple[np.ndarray, list[str]]:
    """The batches' first_lane, padded with -1 to width, as indices into one list of lane names (each distinct
    list of the batches' once, in turn)."""
    names: list[str] = []
    offsets: dict[int, int] = {}  # id of a batch's lane_names -> where it starts in names
    parts = []
    for b in batches:
        if id(b.lane_names) not in offsets:
            offsets[id(b.lane_names)] = len(names)
            names.extend(b.lane_names)
        first = np.where(b.first_lane >= 0, b.first_lane + offsets[id(b.lane_names)], -1)
        parts.append(np.pad(first, ((0, 0), (0, width - first.shape[1])), constant_values=-1))
    return np.concatenate(parts), names
