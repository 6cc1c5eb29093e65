"""Small hand-made maps and histories for tests (no file I/O)."""

from __future__ import annotations

import math

import numpy as np

from edge_pred.contract import OBS_STEPS
from edge_pred.features import AgentHistory
from edge_pred.maps import FrameLanes, Lane, LaneMap


def libm_cos_sin(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosines and sines by libm (`math`), as the kernels compute them: numpy's float64 cos and sin may be
    another implementation (SVML on an AVX-512 host), so a bit-for-bit reference takes these."""
    values = angles.tolist()
    return np.array([math.cos(a) for a in values]), np.array([math.sin(a) for a in values])


def straight(x0: float, x1: float, y: float, n: int = 11) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


def hand_made_lanes(polylines: list[list[np.ndarray]], lane_ids: list[list[str]]) -> FrameLanes:
    """Candidate lanes given by hand: per agent, its centerlines (P, 2) float64 (one P for all), best first,
    and the one lane id of each (offsets, heading errors and costs 0)."""
    agent = np.array([a for a, lines in enumerate(polylines) for _ in lines], dtype=np.int64)
    slot = np.array([j for lines in polylines for j in range(len(lines))], dtype=np.int64)
    names = [lane_id for ids in lane_ids for lane_id in ids]
    index, zero = np.arange(len(names), dtype=np.int64), np.zeros(len(names))
    lines = np.array([line for lines in polylines for line in lines], dtype=float)
    return FrameLanes(len(polylines), agent, slot, lines, zero, zero, zero, index, index + 1, index, names)


def bounded_lane(lane_id: str, centre: np.ndarray, **topology) -> Lane:
    """A lane 3.5 m wide around a straight-ish centerline (boundaries offset in y)."""
    return Lane(lane_id, centre, left=centre + [0.0, 1.75], right=centre - [0.0, 1.75], **topology)


def two_lane_road_with_fork() -> LaneMap:
    """Lanes R (y=0) and L (y=3.5) from x=0 to 100 eastbound; R continues as R2 (straight) or F (fork up-right).

    W (y=-3.5) runs westbound: opposite direction, never a neighbour.
    """
    fork = np.stack([np.linspace(100, 150, 11), np.linspace(0, -25, 11)], axis=1)
    return LaneMap(
        [
            bounded_lane("R", straight(0, 100, 0.0), successors=["R2", "F"], left_neighbour="L"),
            bounded_lane("L", straight(0, 100, 3.5), successors=["L2"], right_neighbour="R"),
            bounded_lane("R2", straight(100, 200, 0.0), predecessors=["R"], left_neighbour="L2"),
            bounded_lane("L2", straight(100, 200, 3.5), predecessors=["L"], right_neighbour="R2"),
            bounded_lane("F", fork, predecessors=["R"]),
            bounded_lane("W", straight(200, 0, -3.5)),
        ],
        name="fork-road",
    )


def history_along(positions_now: np.ndarray, velocities: np.ndarray, valid: np.ndarray | None = None) -> AgentHistory:
    """Constant-velocity histories ending at positions_now (A, 2) with velocities (A, 2)."""
    steps = np.arange(-OBS_STEPS + 1, 1) * 0.1
    pos = positions_now[:, None] + steps[None, :, None] * velocities[:, None]
    vel = np.repeat(velocities[:, None], OBS_STEPS, axis=1)
    heading = np.repeat(np.arctan2(velocities[:, 1], velocities[:, 0])[:, None], OBS_STEPS, axis=1)
    if valid is None:
        valid = np.ones(pos.shape[:2], dtype=bool)
    return AgentHistory([str(i) for i in range(len(pos))], pos, vel, heading, valid)


def brute_force_nearest(xy: np.ndarray, count: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The neighbour search that `kernels.agents.nearest_within` replaced: every distance, a stable sort of
    each row (the agent itself last), its first count: order (A, count) (agents beyond radius included), idx
    (those beyond radius replaced by the agent itself) and mask (A, count), True within radius."""
    with np.errstate(invalid="ignore"):
        dx, dy = xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1]
        dist = np.sqrt(dx * dx + dy * dy)
    np.fill_diagonal(dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :count]
    mask = np.take_along_axis(dist, order, axis=1) <= radius
    return order, np.where(mask, order, np.arange(len(xy))[:, None]), mask


def brute_force_neighbours(origin: np.ndarray, yaw: np.ndarray, max_nbrs: int, radius: float):
    """nbr_idx, nbr_rel, nbr_mask as `build_features` made them before the search became a kernel: the
    brute-force search and the numpy expressions of the neighbours' poses in each agent's frame."""
    count = min(max(1, min(max_nbrs, len(origin) - 1)), len(origin))
    order, idx, mask = brute_force_nearest(origin, count, radius)
    c, s = (v[:, None] for v in libm_cos_sin(yaw))
    d, rel_yaw = origin[order] - origin[:, None], yaw[order] - yaw[:, None]
    rel_cos, rel_sin = (v.reshape(rel_yaw.shape) for v in libm_cos_sin(rel_yaw.ravel()))
    rel = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], rel_cos, rel_sin], axis=-1)
    return idx, np.where(mask[..., None], rel, 0.0).astype(np.float32), mask


def separate_call_features(history: AgentHistory, candidates: FrameLanes | None, max_lanes: int, max_neighbours: int,
                           rows: np.ndarray | None = None, velocities: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The model inputs as `build_features` (rows None) and `own_history_features` built them before their
    fused kernel calls: numpy's yaw and lane widths, libm's cosines and sines, around one kernel per part (histories,
    neighbour search, neighbour poses, lanes) and FrameLanes.first_lanes. The arrays by FeatureBatch field."""
    from edge_pred.contract import LANE_POINTS, NEIGHBOUR_RADIUS_M
    from edge_pred.features import last_yaw
    from edge_pred.kernels.agents import agent_frame_history, nearest_within, neighbour_poses
    from edge_pred.kernels.lanes import agent_frame_lanes

    rows = np.arange(history.num_agents) if rows is None else rows
    velocities = history.velocities if velocities is None else velocities
    count = len(rows)
    origin = history.positions[rows, -1].astype(float)
    yaw = last_yaw(history.headings[rows, -1], velocities[rows, -1])
    cos, sin = libm_cos_sin(yaw)
    hist_pos, hist_vel = (np.empty((count, OBS_STEPS, 2), dtype=np.float32) for _ in range(2))
    hist_len = np.empty(count, dtype=np.int64)
    agent_frame_history(np.asarray(history.positions, dtype=float), np.asarray(velocities, dtype=float),
                        np.ascontiguousarray(history.valid), rows, origin, cos, sin, hist_pos, hist_vel, hist_len)
    most = 0 if candidates is None else int(candidates.slot.max(initial=-1)) + 1
    width = min(max(1, most), max_lanes)
    lanes, lane_mask = np.zeros((count, width, LANE_POINTS, 2), dtype=np.float32), np.zeros((count, width), dtype=bool)
    first_lane = np.full((count, width), -1, dtype=np.int64)
    if candidates is not None:
        agent_frame_lanes(candidates.polyline, candidates.agent, candidates.slot, origin, cos, sin, lanes, lane_mask)
        first_lane = candidates.first_lanes(width)
    m = min(max(1, min(max_neighbours, count - 1)), count)
    if max_neighbours == 0:
        idx, rel, mask = np.arange(count)[:, None].repeat(m, axis=1), np.zeros((count, m, 4), np.float32), np.zeros((count, m), bool)
    else:
        idx, mask = nearest_within(origin, m, NEIGHBOUR_RADIUS_M)
        rel_yaw = yaw[idx] - yaw[:, None]
        rel_cos, rel_sin = (v.reshape(rel_yaw.shape) for v in libm_cos_sin(rel_yaw.ravel()))
        rel = neighbour_poses(origin, cos, sin, idx, mask, rel_cos, rel_sin)
    return dict(hist_pos=hist_pos, hist_vel=hist_vel, hist_len=hist_len, lanes=lanes, lane_mask=lane_mask, nbr_idx=idx,
                nbr_rel=rel, nbr_mask=mask, origin=origin, yaw=yaw, first_lane=first_lane)
