"""The features' loops (`edge_pred.features`): histories in each agent's frame, nearest other agents."""

from __future__ import annotations

import math

import numpy as np

from edge_pred.kernels.compile import B2, F1, F2, F3, I1, compiled


@compiled(f"void({F3}, {F3}, {B2}, {F2}, {F1}, {F1}, float32[:, :, ::1], float32[:, :, ::1], {I1})")
def agent_frame_history(positions, velocities, valid, origin, cos, sin, hist_pos, hist_vel, hist_len):
    """Per agent a: its valid steps' positions (less origin[a], origin (A, 2)) and velocities rotated by -yaw[a]
    (cos, sin of it), first and in time order, into hist_pos and hist_vel (A, T, 2), zeros after; their
    count into hist_len. NaN becomes 0 and +-inf the largest finite float, as np.nan_to_num does."""
    big = np.finfo(np.float64).max
    for a in range(positions.shape[0]):
        c, s = cos[a], sin[a]
        k = 0
        for t in range(positions.shape[1]):
            x, y = positions[a, t, 0], positions[a, t, 1]
            if not (valid[a, t] and math.isfinite(x) and math.isfinite(y)):
                continue
            dx, dy = x - origin[a, 0], y - origin[a, 1]
            hist_pos[a, k, 0], hist_pos[a, k, 1] = c * dx + s * dy, -s * dx + c * dy
            vx, vy = velocities[a, t, 0], velocities[a, t, 1]
            vx = 0.0 if vx != vx else min(max(vx, -big), big)
            vy = 0.0 if vy != vy else min(max(vy, -big), big)
            vx, vy = vx - 0.0, vy - 0.0  # to_agent_frame's subtraction of a zero origin
            hist_vel[a, k, 0], hist_vel[a, k, 1] = c * vx + s * vy, -s * vx + c * vy
            k += 1
        hist_len[a] = k
        for t in range(k, positions.shape[1]):
            hist_pos[a, t, 0] = hist_pos[a, t, 1] = hist_vel[a, t, 0] = hist_vel[a, t, 1] = 0.0


@compiled(f"Tuple((int64[:, ::1], {F2}))({F2}, int64)")
def nearest_others(xy, count):
    """Per agent i: the `count` other agents nearest to it (stable in index order among equal distances) and
    their distances, np.sqrt(dx * dx + dy * dy) with dx = xy[i, 0] - xy[j, 0]: (A, count) each; xy: (A, 2)."""
    agents = len(xy)
    order, nearest = np.empty((agents, count), dtype=np.int64), np.empty((agents, count))
    dist = np.empty(agents)
    for i in range(agents):
        for j in range(agents):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            dist[j] = math.sqrt(dx * dx + dy * dy)
        dist[i] = np.inf
        ranked = np.argsort(dist, kind="mergesort")
        for k in range(count):
            order[i, k], nearest[i, k] = ranked[k], dist[ranked[k]]
    return order, nearest


@compiled(f"Tuple((int64[:, ::1], float32[:, :, ::1], {B2}))({F2}, {F1}, {F1}, int64[:, ::1], {F2}, {F2}, {F2}, float64)")
def neighbour_poses(origin, cos, sin, order, dist, rel_cos, rel_sin, radius):
    """Per agent a and neighbour slot k (order, dist (A, M): `nearest_others`): whether the other agent j =
    order[a, k] is within radius; then j (else a itself), and (x, y) of origin[j] - origin[a] rotated by -yaw[a]
    (cos, sin of it) with the cosine and sine of their heading difference (rel_cos, rel_sin (A, M)), as float32
    (else zeros): idx (A, M), rel (A, M, 4), mask (A, M)."""
    agents, slots = order.shape
    idx = np.empty((agents, slots), dtype=np.int64)
    rel = np.zeros((agents, slots, 4), dtype=np.float32)
    mask = np.empty((agents, slots), dtype=np.bool_)
    for a in range(agents):
        c, s = cos[a], sin[a]
        for k in range(slots):
            j = order[a, k]
            mask[a, k] = dist[a, k] <= radius
            idx[a, k] = j if mask[a, k] else a
            if mask[a, k]:
                dx, dy = origin[j, 0] - origin[a, 0], origin[j, 1] - origin[a, 1]
                rel[a, k, 0], rel[a, k, 1] = c * dx + s * dy, -s * dx + c * dy
                rel[a, k, 2], rel[a, k, 3] = rel_cos[a, k], rel_sin[a, k]
    return idx, rel, mask
