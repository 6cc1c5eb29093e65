"""The features' loops (`edge_pred.features`): histories in each agent's frame, nearest other agents,
the frame's poses and the features in one call (`agent_inputs`), and the agent plan's count of observed steps
(`edge_pred.runtime.pipeline.stages.plan_agents`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from edge_pred.kernels.compile import B2, F1, F2, F3, I1, compiled
from edge_pred.kernels.lanes import agent_frame_lanes, finite


@compiled(f"boolean[::1]({B2}, int64)")
def observed_at_least(valid, steps):
    """(A,) whether each row of valid (A, T) holds at least `steps` observed steps: valid.sum(axis=1) >= steps,
    without numpy's reduction of short rows (5x slower at 240 rows)."""
    out = np.empty(valid.shape[0], dtype=np.bool_)
    for a in range(valid.shape[0]):
        count = 0
        for t in range(valid.shape[1]):
            count += valid[a, t]
        out[a] = count >= steps
    return out


@njit(inline="always")
def agent_frame_history(positions, velocities, valid, rows, origin, cos, sin, hist_pos, hist_vel, hist_len):
    """Per output row k, agent a = rows[k] (rows (R,)): its valid steps' positions (less origin[k], origin (R, 2))
    and velocities rotated by -yaw[k] (cos, sin of it), first and in time order, into hist_pos and hist_vel
    (R, T, 2), zeros after; their count into hist_len (R,). NaN becomes 0 and +-inf the largest finite float, as
    np.nan_to_num does. positions and velocities (A, T, 2) may be strided views (the track table's state), read
    where they are: the rows are never gathered first."""
    big = np.finfo(np.float64).max
    for k in range(len(rows)):
        a, c, s = rows[k], cos[k], sin[k]
        n = 0
        for t in range(positions.shape[1]):
            x, y = positions[a, t, 0], positions[a, t, 1]
            if not (valid[a, t] and math.isfinite(x) and math.isfinite(y)):
                continue
            dx, dy = x - origin[k, 0], y - origin[k, 1]
            hist_pos[k, n, 0], hist_pos[k, n, 1] = c * dx + s * dy, -s * dx + c * dy
            vx, vy = velocities[a, t, 0], velocities[a, t, 1]
            vx = 0.0 if vx != vx else min(max(vx, -big), big)
            vy = 0.0 if vy != vy else min(max(vy, -big), big)
            vx, vy = vx - 0.0, vy - 0.0  # to_agent_frame's subtraction of a zero origin
            hist_vel[k, n, 0], hist_vel[k, n, 1] = c * vx + s * vy, -s * vx + c * vy
            n += 1
        hist_len[k] = n
        for t in range(n, positions.shape[1]):
            hist_pos[k, t, 0] = hist_pos[k, t, 1] = hist_vel[k, t, 0] = hist_vel[k, t, 1] = 0.0


@njit(inline="always")
def _keep(idx, dist, found, j, d):
    """Insert other agent j at distance d into the `found` ranked slots (idx, dist (M,)) of one agent, ranked by
    distance, then index; the last one is dropped when all M slots are full and j ranks after it. Returns the
    slots now filled."""
    slots, k = len(idx), found
    if k == slots:
        if d > dist[k - 1] or (d == dist[k - 1] and j > idx[k - 1]):
            return found
        k -= 1
    else:
        found += 1
    while k > 0 and (d < dist[k - 1] or (d == dist[k - 1] and j < idx[k - 1])):
        idx[k], dist[k] = idx[k - 1], dist[k - 1]
        k -= 1
    idx[k], dist[k] = j, d
    return found


@njit(inline="always")
def _finite_rows(xy):
    """The rows of xy (A, 2) whose coordinates are both finite, in order."""
    rows, count = np.empty(len(xy), dtype=np.int64), 0
    for a in range(len(xy)):
        if math.isfinite(xy[a, 0]) and math.isfinite(xy[a, 1]):
            rows[count] = a
            count += 1
    return rows[:count]


@njit(inline="always")
def _spread(xy, rows, axis):
    """np.ptp(xy[rows, axis]) of rows (at least one)."""
    low = high = xy[rows[0], axis]
    for a in rows:
        low, high = min(low, xy[a, axis]), max(high, xy[a, axis])
    return high - low


@njit(inline="always")
def _sorted_by(xy, rows, axis):
    """rows ordered by xy[rows, axis]: a bottom-up merge sort (stable, though the order of equal values does
    not matter to nearest_within), in loops rather than np.argsort, whose compile costs seconds."""
    count = len(rows)
    src, dst = rows.copy(), np.empty(count, dtype=np.int64)
    width = 1
    while width < count:
        for lo in range(0, count, 2 * width):
            mid, hi = min(lo + width, count), min(lo + 2 * width, count)
            i, j = lo, mid
            for k in range(lo, hi):
                if j < hi and (i == mid or xy[src[j], axis] < xy[src[i], axis]):
                    dst[k] = src[j]
                    j += 1
                else:
                    dst[k] = src[i]
                    i += 1
        src, dst = dst, src
        width *= 2
    return src


SURELY_FARTHER = 1.0 + 1e-12  # nearest_within: a squared distance beyond (this x reach)**2 has its root beyond reach


@njit(inline="always")
def nearest_within(xy, count, radius):
    """Per agent i: the `count` other agents nearest to it within radius (np.sqrt(dx * dx + dy * dy) <= radius,
    dx = xy[i, 0] - xy[j, 0]), nearest first and in index order among equal distances, then i itself in the
    slots left: idx (A, count) and mask (A, count), True where a slot holds another agent; xy: (A, 2).

    Each agent scans the others in order of the coordinate that spreads wider (x, or y), on one side of its own
    then on the other, and stops on a side at the first gap in that coordinate beyond the radius or, once its
    slots are full, beyond its farthest kept distance (at least 2**-500): a distance is never less than |dx| or
    |dy|, in floating point too (sqrt(fl(dx * dx)) = |dx| where dx * dx does not underflow, above 2**-511). An
    agent with a non-finite coordinate is at no finite distance from any other. An other whose squared distance
    fl(dx * dx + dy * dy) lies beyond (SURELY_FARTHER * reach)**2 (reach: the radius, or once the slots are full
    the farthest kept distance) is passed over without its square root: that root lies beyond reach (sqrt
    rounds correctly, and SURELY_FARTHER's 1e-12 is far above the few ulp of the rounding), so it would be
    neither within the radius nor kept."""
    agents = len(xy)
    idx, mask = np.empty((agents, count), dtype=np.int64), np.zeros((agents, count), dtype=np.bool_)
    for i in range(agents):
        for k in range(count):
            idx[i, k] = i
    kept, dist = np.empty(count, dtype=np.int64), np.empty(count)  # one agent's slots, as they fill
    finite = _finite_rows(xy)
    axis = 1 if len(finite) and _spread(xy, finite, 1) > _spread(xy, finite, 0) else 0
    ranked = _sorted_by(xy, finite, axis)
    key = np.empty(len(ranked))  # the scanned coordinate, in scan order
    for p in range(len(ranked)):
        key[p] = xy[ranked[p], axis]
    for p in range(len(ranked)):
        i = ranked[p]
        reach, found = radius, 0
        beyond = (SURELY_FARTHER * reach) ** 2
        for step in (1, -1):
            q = p + step
            while 0 <= q < len(ranked):
                if abs(key[p] - key[q]) > reach:
                    break
                j = ranked[q]
                dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
                squared = dx * dx + dy * dy
                if squared <= beyond:
                    d = math.sqrt(squared)
                    if d <= radius:
                        found = _keep(kept, dist, found, j, d)
                        if found == count:
                            reach = max(dist[count - 1], 2.0**-500)
                            beyond = (SURELY_FARTHER * reach) ** 2
                q += step
        for k in range(found):
            idx[i, k], mask[i, k] = kept[k], True
    return idx, mask


@njit(inline="always")
def neighbour_poses(origin, cos, sin, idx, mask, rel_cos, rel_sin):
    """Per agent a and neighbour slot k (idx, mask (A, M): `nearest_within`) holding another agent j =
    idx[a, k]: (x, y) of origin[j] - origin[a] rotated by -yaw[a] (cos, sin of it) with the cosine and sine of
    their heading difference (rel_cos, rel_sin (A, M)), as float32; zeros in the other slots: (A, M, 4)."""
    agents, slots = idx.shape
    rel = np.zeros((agents, slots, 4), dtype=np.float32)
    for a in range(agents):
        c, s = cos[a], sin[a]
        for k in range(slots):
            if mask[a, k]:
                j = idx[a, k]
                dx, dy = origin[j, 0] - origin[a, 0], origin[j, 1] - origin[a, 1]
                rel[a, k, 0], rel[a, k, 1] = c * dx + s * dy, -s * dx + c * dy
                rel[a, k, 2], rel[a, k, 3] = rel_cos[a, k], rel_sin[a, k]
    return rel


@njit(inline="always")
def frame_poses(positions, velocities, headings, rows, slots, search, radius):
    """Per output row k, agent a = rows[k] of positions, velocities (A, T, 2) and headings (A, T) (strided views
    read where they are): the origin of its frame, its last position, and its yaw, its last heading or, where that
    is not finite, the direction of its np.nan_to_num'd last velocity (`features.last_yaw`, by math.atan2 as
    `kernels.lanes.last_poses` takes it); with search, its `slots` nearest others within radius
    (`nearest_within` of the origins), else the slots padded (itself, no mask); and the angles whose cosines
    and sines the features take (`agent_features`): the yaws, then each slot's heading difference
    yaw[idx[k, j]] - yaw[k], row by row. origin (R, 2), yaw (R,), idx and mask (R, slots), angles
    (R + R * slots,) (`agent_inputs`)."""
    big = np.finfo(np.float64).max
    count, last = len(rows), positions.shape[1] - 1
    origin, yaw = np.empty((count, 2)), np.empty(count)
    for k in range(count):
        a = rows[k]
        origin[k, 0], origin[k, 1] = positions[a, last, 0], positions[a, last, 1]
        heading = headings[a, last]
        if math.isfinite(heading):
            yaw[k] = heading
        else:
            yaw[k] = math.atan2(finite(velocities[a, last, 1], big), finite(velocities[a, last, 0], big))
    if search:
        idx, mask = nearest_within(origin, slots, radius)
    else:
        idx, mask = np.empty((count, slots), dtype=np.int64), np.zeros((count, slots), dtype=np.bool_)
        for k in range(count):
            for j in range(slots):
                idx[k, j] = k
    angles = np.empty(count + count * slots)
    for k in range(count):
        angles[k] = yaw[k]
        for j in range(slots):
            angles[count + k * slots + j] = yaw[idx[k, j]] - yaw[k]
    return origin, yaw, idx, mask, angles


@njit(inline="always")
def agent_features(positions, velocities, valid, rows, origin, cos, sin, idx, mask, lines, agent, slot, lane_index, lane_start,
                   max_lanes, lane_points):
    """The features of `frame_poses`' R rows (origin, idx, mask; cos and sin of its angles): the histories
    (`agent_frame_history`: hist_pos, hist_vel (R, T, 2), hist_len (R,)); the first max_lanes candidates of each
    row (candidate k: polyline lines[k], row agent[k], rank slot[k], first lane lane_index[lane_start[k]]:
    maps.FrameLanes) resampled to lane_points in its frame (`agent_frame_lanes`: lanes (R, L, lane_points, 2),
    zeros where none, and lane_mask (R, L), L = min(max_lanes, max(1, the most any row has))) and their first
    lanes (R, L) (-1 where none: FrameLanes.first_lanes); and the neighbours' poses (`neighbour_poses`:
    (R, slots, 4)) (`agent_inputs`)."""
    count, slots = idx.shape
    steps = positions.shape[1]
    hist_pos, hist_vel = np.empty((count, steps, 2), dtype=np.float32), np.empty((count, steps, 2), dtype=np.float32)
    hist_len = np.empty(count, dtype=np.int64)
    agent_frame_history(positions, velocities, valid, rows, origin, cos[:count], sin[:count], hist_pos, hist_vel, hist_len)
    most = 0
    for k in range(len(slot)):
        most = max(most, slot[k] + 1)
    width = min(max(1, most), max_lanes)
    lanes, lane_mask = np.zeros((count, width, lane_points, 2), dtype=np.float32), np.zeros((count, width), dtype=np.bool_)
    agent_frame_lanes(lines, agent, slot, origin, cos[:count], sin[:count], lanes, lane_mask)
    first_lane = np.full((count, width), -1, dtype=np.int64)
    for k in range(len(slot)):
        if slot[k] < width:
            first_lane[agent[k], slot[k]] = lane_index[lane_start[k]]
    rel = neighbour_poses(origin, cos[:count], sin[:count], idx, mask, cos[count:].reshape((count, slots)),
                          sin[count:].reshape((count, slots)))
    return hist_pos, hist_vel, hist_len, lanes, lane_mask, first_lane, rel


INPUTS = (f"Tuple(({F2}, {F1}, int64[:, ::1], {B2}, float32[:, :, ::1], float32[:, :, ::1], int64[::1], float32[:, :, :, ::1], "
          f"{B2}, int64[:, ::1], float32[:, :, ::1]))")  # agent_inputs' outputs


@compiled(f"{INPUTS}(float64[:, :, :], float64[:, :, :], float64[:, :], {B2}, {I1}, int64, boolean, float64, {F3}, {I1}, {I1}, "
          f"{I1}, {I1}, int64, int64)")
def agent_inputs(positions, velocities, headings, valid, rows, slots, search, radius, lines, agent, slot, lane_index,
                 lane_start, max_lanes, lane_points):
    """The model inputs of history rows `rows` in one call: `frame_poses` (origin, yaw, idx, mask), the cosines and
    sines of its angles by libm (`math.cos`, `math.sin`, as the other kernels take them: the same bits wherever
    train, eval, serve and replay run, whatever numpy's own trigonometry dispatches to), and `agent_features` of them (hist_pos, hist_vel, hist_len, lanes, lane_mask,
    first_lane, nbr_rel)."""
    origin, yaw, idx, mask, angles = frame_poses(positions, velocities, headings, rows, slots, search, radius)
    cos, sin = np.empty(len(angles)), np.empty(len(angles))
    for i in range(len(angles)):
        cos[i], sin[i] = math.cos(angles[i]), math.sin(angles[i])
    hist_pos, hist_vel, hist_len, lanes, lane_mask, first_lane, rel = agent_features(
        positions, velocities, valid, rows, origin, cos, sin, idx, mask, lines, agent, slot, lane_index, lane_start, max_lanes,
        lane_points)
    return origin, yaw, idx, mask, hist_pos, hist_vel, hist_len, lanes, lane_mask, first_lane, rel
