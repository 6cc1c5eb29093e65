"""The lane lookup's loops (`edge_pred.maps`): closest segments, the start lanes near each agent on the lane
grid, side neighbours, arc-length resampling, lane sequences along successors and near-duplicate
candidates; and the candidates' lanes in each agent's frame (`edge_pred.features`).

The kernels are compiled with error_model="numpy": no ZeroDivisionError branch on each division (none of
theirs divides by zero where the quotient is used: segments' denom is at least 1e-12, a grid cell and the cost
scales positive): the same bits."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from edge_pred.kernels.compile import F1, F2, F3, I1, compiled


I2 = "int64[:, ::1]"
SEGMENTS = F2  # maps._Segments.table (8, S): ax, ay, abx, aby, denom, length, cumlen, heading of each segment
PAIRS = f"Tuple(({I1}, {I1}, {F1}, {F1}, {F1}))"  # maps._Pairs: agent, lane, arc_length, lateral_offset, lane_heading


@njit(inline="always")
def _closer(x, y, lo, hi, segments, best_d2, best_s, best_t):
    """The closest to point (x, y) of segments lo to hi - 1 and the best so far (squared distance, segment,
    clipped parameter t along it; the earlier of equally close ones)."""
    ax, ay, abx, aby, denom = segments[0], segments[1], segments[2], segments[3], segments[4]
    for s in range(lo, hi):
        t = min(max(((x - ax[s]) * abx[s] + (y - ay[s]) * aby[s]) / denom[s], 0.0), 1.0)
        gx, gy = x - (ax[s] + t * abx[s]), y - (ay[s] + t * aby[s])
        d2 = gx * gx + gy * gy
        if d2 < best_d2:
            best_d2, best_s, best_t = d2, s, t
    return best_d2, best_s, best_t


@njit(inline="always")
def _signed_distance(x, y, s, d2, segments):
    """The distance sqrt(d2) of point (x, y) from segment s, positive on its left."""
    cross = segments[2, s] * (y - segments[1, s]) - segments[3, s] * (x - segments[0, s])
    return math.copysign(math.sqrt(d2), cross)


@compiled(f"Tuple(({F1}, {F1}, {I1}))({I1}, {I1}, {F2}, {I1}, {I1}, {SEGMENTS})", error_model="numpy")
def project_pairs(agent, lane, xy, seg_start, seg_count, segments):
    """Per (agent, lane) pair p: the closest segment of lane[p] to point xy[agent[p]] (xy: (A, 2); the first of
    equally close ones), the clipped parameter t along it and the signed distance (left positive)."""
    pairs = len(lane)
    t_best, signed, seg_best = np.empty(pairs), np.empty(pairs), np.empty(pairs, dtype=np.int64)
    for p in range(pairs):
        x, y, first = xy[agent[p], 0], xy[agent[p], 1], seg_start[lane[p]]
        d2, seg_best[p], t_best[p] = _closer(x, y, first, first + seg_count[lane[p]], segments, np.inf, first, 0.0)
        signed[p] = _signed_distance(x, y, seg_best[p], d2, segments)
    return t_best, signed, seg_best


@njit(inline="always")
def _sample_row(out, r, start, stop, xp, fp, lo_row, last, num):
    """out[r]: `num` arc lengths equally spaced from start to stop (as np.linspace computes them, but for steps
    too small for a normal float) and np.interp of the x and y of fp (2, M) at them over xp[lo_row : last + 1]
    (nondecreasing; xp[last + 1] NaN, which ends the search)."""
    step = (stop - start) / (num - 1)
    lo = lo_row
    for k in range(num):
        x = stop if k == num - 1 else k * step + start
        if xp[lo] > x:  # x below the previous one (rounding): from the first index again
            lo = lo_row
        while xp[lo + 1] <= x:  # the last index whose xp <= x, or lo_row where none is (NaN <= x is False)
            lo += 1
        x0, fx, fy = xp[lo], fp[0, lo], fp[1, lo]
        if lo == last or x <= x0:
            out[r, k, 0], out[r, k, 1] = fx, fy
        else:
            span, along = xp[lo + 1] - x0, x - x0
            out[r, k, 0] = (fp[0, lo + 1] - fx) / span * along + fx
            out[r, k, 1] = (fp[1, lo + 1] - fy) / span * along + fy


@njit(inline="always")
def _right_of(values, lo, hi, x):
    """lo + np.searchsorted(values[lo:hi], x, side="right") of nondecreasing values: the first index from lo
    whose value is above x (NaN, sorted last, is), by bisection."""
    while lo < hi:
        mid = (lo + hi) // 2
        if values[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


JOIN_GAP_M = 0.05  # a lane that starts within this of where the previous one ends (in x and in y) shares its point


@compiled(f"{F3}({I1}, {I1}, {F1}, {F1}, {F2}, {F1}, {F1}, {I1}, int64)", error_model="numpy")
def sample_sequences(seq_start, seq_lanes, start, end, points, point_step, point_arc, lane_start, num):
    """Per lane sequence c (the lanes seq_lanes[seq_start[c] : seq_start[c + 1]], indices into the lanes whose
    centerlines are points[lane_start[l] : lane_start[l + 1]] (P, 2), point_step[i] the distance from
    points[i - 1] to points[i] of a lane, as sqrt(dx * dx + dy * dy), and point_arc[i] their running sum from
    the lane's first point, 0 there): its joined centerline (each next lane's first point left out where it
    lies within JOIN_GAP_M of the previous lane's last point, in x and in y), sampled at `num` arc lengths
    equally spaced from max(0, start[c]) to min(its length, end[c]) (no less than the start), as np.linspace
    and np.interp over np.cumsum of the segment lengths: (C, num, 2). The centerline is joined only from its
    first lane's last point at or before the start (point_arc: the same running sum) up to its first point
    beyond end[c] (the samples need no more)."""
    count = len(seq_start) - 1
    width = 0
    for c in range(count):
        size = 0
        for e in range(seq_start[c], seq_start[c + 1]):
            size += lane_start[seq_lanes[e] + 1] - lane_start[seq_lanes[e]]
        width = max(width, size)
    xp, fp = np.empty(width + 1), np.empty((2, width))
    out = np.empty((count, num, 2))
    for c in range(count):
        lo, stop = (start[c] if start[c] > 0.0 else 0.0), end[c]
        n, arc = 0, 0.0  # arc: xp[n - 1], the running sum, kept in a register rather than read back from xp
        for e in range(seq_start[c], seq_start[c + 1]):
            lane = seq_lanes[e]
            first, past = lane_start[lane], lane_start[lane + 1]
            if n == 0:  # from the last point at or before lo: its running sum is the joined one's
                first = _right_of(point_arc, first, past, lo) - 1
                arc = point_arc[first]
            else:  # from the previous lane's last point (a lane has two points at least)
                if abs(points[first, 0] - fp[0, n - 1]) <= JOIN_GAP_M and abs(points[first, 1] - fp[1, n - 1]) <= JOIN_GAP_M:
                    first += 1
                dx, dy = points[first, 0] - fp[0, n - 1], points[first, 1] - fp[1, n - 1]
                arc += math.sqrt(dx * dx + dy * dy)
            fp[0, n], fp[1, n], xp[n] = points[first, 0], points[first, 1], arc
            n += 1
            if arc > stop:
                break
            for i in range(first + 1, past):  # the lane's own steps, without a test of the first point's per point
                arc += point_step[i]
                fp[0, n], fp[1, n], xp[n] = points[i, 0], points[i, 1], arc
                n += 1
                if arc > stop:
                    break
            if arc > stop:
                break
        xp[n] = np.nan  # _sample_row's end of the search
        hi = stop if stop < arc else arc
        _sample_row(out, c, lo, hi if hi > lo else lo, xp, fp, 0, n - 1, num)
    return out


@njit(inline="always")
def agent_frame_lanes(lines, agent, slot, origin, cos, sin, lanes, mask):
    """Per k with slot[k] < L: the polyline lines[k] (C, P, 2) resampled to N = lanes.shape[2] points equally
    spaced along its arc length (np.linspace and np.interp over the running sum of its segment lengths; its
    first point where its length is 0), in the frame of agent a = agent[k] (moved by -origin[a], turned by the
    angle whose cosine and sine are cos[a] and sin[a], as `features.to_agent_frame` does), into lanes[a,
    slot[k]] (A, L, N, 2) float32; mask[a, slot[k]] = True."""
    points, num = lines.shape[1], lanes.shape[2]
    xp, fp, line = np.empty(points + 1), np.empty((2, points)), np.empty((1, num, 2))
    xp[points] = np.nan  # _sample_row's end of the search
    for k in range(len(agent)):
        if slot[k] >= lanes.shape[1]:
            continue
        length = 0.0
        for i in range(points):
            if i > 0:
                dx, dy = lines[k, i, 0] - lines[k, i - 1, 0], lines[k, i, 1] - lines[k, i - 1, 1]
                length += math.sqrt(dx * dx + dy * dy)
            xp[i], fp[0, i], fp[1, i] = length, lines[k, i, 0], lines[k, i, 1]
        _sample_row(line, 0, 0.0, length, xp, fp, 0, points - 1, num)
        a, j = agent[k], slot[k]
        c, s = cos[a], sin[a]
        for n in range(num):
            x, y = (line[0, n, 0], line[0, n, 1]) if length > 0.0 else (lines[k, 0, 0], lines[k, 0, 1])
            dx, dy = x - origin[a, 0], y - origin[a, 1]
            lanes[a, j, n, 0] = c * dx + s * dy
            lanes[a, j, n, 1] = -s * dx + c * dy
        mask[a, j] = True


MAX_SEQUENCE_LANES = 12  # a lane sequence stops growing at this many lanes


@njit(inline="always")
def _widest(start):
    """np.max(np.diff(start)) of offsets start (at least 2): the most entries any run between them holds."""
    widest = start[1] - start[0]
    for i in range(2, len(start)):
        widest = max(widest, start[i] - start[i - 1])
    return widest


@njit(inline="always")
def _holds(stack_seq, row, depth, lane):
    """Whether lane is among the first depth lanes of stack_seq[row]."""
    for d in range(depth):
        if stack_seq[row, d] == lane:
            return True
    return False


@compiled(f"Tuple(({I1}, {I1}, {I1}))({I1}, {F1}, {I1}, {I1}, {F1}, int64)", error_model="numpy")
def lane_sequences(start, remaining, succ_start, succ, length, max_sequences):
    """Per pair p, the lane sequences from lane start[p] along successors (succ[succ_start[l] :
    succ_start[l + 1]] of lane l, in their order; none already in the sequence) until remaining[p] minus the
    lengths of the lanes added is no longer positive, depth first, at most max_sequences: the pair of each
    sequence (C,), where each starts in `lanes` (C + 1,), and the lanes of all of them, concatenated."""
    degree = max(1, _widest(succ_start)) if len(succ_start) > 1 else 1
    stack_seq = np.empty((MAX_SEQUENCE_LANES * degree + 1, MAX_SEQUENCE_LANES), dtype=np.int64)
    stack_depth, stack_left = np.empty(len(stack_seq), dtype=np.int64), np.empty(len(stack_seq))
    pair_of = np.empty(len(start) * max_sequences, dtype=np.int64)
    offsets = np.zeros(len(start) * max_sequences + 1, dtype=np.int64)
    lanes = np.empty(len(start) * max_sequences * MAX_SEQUENCE_LANES, dtype=np.int64)
    picked = np.empty(degree, dtype=np.int64)
    count = 0
    for p in range(len(start)):
        stack_seq[0, 0], stack_depth[0], stack_left[0] = start[p], 1, remaining[p]
        top, found = 1, 0
        while top > 0 and found < max_sequences:
            top -= 1
            depth, left = stack_depth[top], stack_left[top]
            n = 0
            if left > 0.0 and depth < MAX_SEQUENCE_LANES:
                last = stack_seq[top, depth - 1]
                for e in range(succ_start[last], succ_start[last + 1]):
                    if not _holds(stack_seq, top, depth, succ[e]):
                        picked[n] = succ[e]
                        n += 1
            if n == 0:
                pair_of[count] = p
                for d in range(depth):
                    lanes[offsets[count] + d] = stack_seq[top, d]
                offsets[count + 1] = offsets[count] + depth
                count += 1
                found += 1
                continue
            for k in range(n - 1, -1, -1):  # the row at top is the prefix of every new one: copied upwards first
                for d in range(depth):
                    stack_seq[top + k, d] = stack_seq[top, d]
                stack_seq[top + k, depth] = picked[n - 1 - k]
                stack_depth[top + k], stack_left[top + k] = depth + 1, left - length[picked[n - 1 - k]]
            top += n
    return pair_of[:count].copy(), offsets[: count + 1].copy(), lanes[: offsets[count]].copy()


@njit(inline="always")
def _farther_on_average(lines, i, j, stride, near_m):
    """Whether the mean distance between lines[i] and lines[j] (C, N, 2) over every stride-th point, summed in
    turn (numpy's mean sums in another order: the same value within a few ulp, tests/test_kernels.py), is above
    near_m: decided at the first point where the running sum over the count is above it, as the whole sum's
    would be (a sum of nonnegative distances only grows, and so does its quotient by the count, in floating
    point too; the lines are finite, so no distance is NaN)."""
    count = (lines.shape[1] - 1) // stride + 1
    total = 0.0
    for p in range(count):
        dx, dy = lines[i, p * stride, 0] - lines[j, p * stride, 0], lines[i, p * stride, 1] - lines[j, p * stride, 1]
        total += math.sqrt(dx * dx + dy * dy)
        if total / count > near_m:
            return True
    return False


@njit(inline="always")
def _sorts_before(p, q):
    """Whether p sorts before q in np.argsort(kind="stable"): smaller first, NaN last, ties in order."""
    return p < q or (q != q and p == p)


@njit(inline="always")
def _stable_order(values, first, last, order):
    """order[:last - first]: the indices of values[first:last] as np.argsort(kind="stable") orders them, by
    insertion (a candidate group is small)."""
    for i in range(last - first):
        j = i
        while j > 0 and _sorts_before(values[first + i], values[first + order[j - 1]]):
            order[j] = order[j - 1]
            j -= 1
        order[j] = i


@compiled(f"Tuple(({I1}, {I1}))({I1}, {F1}, {F3}, int64, float64)", error_model="numpy")
def ranked_candidates(owner, cost, lines, max_lanes, near_m):
    """Per owner (owner (C,) nondecreasing: each agent's candidates together), its candidates by cost (the
    earlier of equal ones first), kept greedily, each farther than near_m on average (every 4th point) from
    every one kept before it (lines (C, 41, 2)), at most max_lanes: the kept indices, grouped by owner, best
    first, and the rank of each among its owner's."""
    kept, slot = np.empty(len(owner), dtype=np.int64), np.empty(len(owner), dtype=np.int64)
    order = np.empty(len(owner), dtype=np.int64)
    count, first = 0, 0
    while first < len(owner):
        last = first
        while last < len(owner) and owner[last] == owner[first]:
            last += 1
        group = count
        _stable_order(cost, first, last, order)
        for r in order[: last - first]:
            if count - group == max_lanes:
                break
            far = True
            for k in range(group, count):
                if not _farther_on_average(lines, first + r, kept[k], 4, near_m):
                    far = False
                    break
            if far:
                kept[count], slot[count] = first + r, count - group
                count += 1
        first = last
    return kept[:count].copy(), slot[:count].copy()


@njit(inline="always")
def _projection(x, y, s, d2, t, segments):
    """The projection of point (x, y) onto its closest segment s of a lane, as maps._Pairs holds it: arc
    length, signed lateral offset and the lane's heading there."""
    return segments[6, s] + t * segments[5, s], _signed_distance(x, y, s, d2, segments), segments[7, s]


@njit(inline="always")
def _project(x, y, lane, seg_start, seg_count, segments):
    """The projection of point (x, y) onto a lane (all its segments)."""
    first = seg_start[lane]
    d2, s, t = _closer(x, y, first, first + seg_count[lane], segments, np.inf, first, 0.0)
    return _projection(x, y, s, d2, t, segments)


@njit(inline="always")
def _wrap_angle(angle):
    """maps.wrap_angle of one angle (the same float operations as numpy's)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


@njit(inline="always")
def _cell(x, y, grid):
    """The grid cell of point (x, y) (grid: maps._LaneGrid.grid: origin x, y, cell size, columns, rows),
    counted row by row; the last cell (columns x rows, empty) for a point outside the grid."""
    i, j = (x - grid[0]) / grid[2], (y - grid[1]) / grid[2]
    if not (0.0 <= i < grid[3] and 0.0 <= j < grid[4]):
        return int(grid[3] * grid[4])
    return int(j) * int(grid[3]) + int(i)


@njit(inline="always")
def _box_square(x, y, box, k):
    """The squared distance of point (x, y) from the box k (box (4, R): x low, y low, x high, y high). For a box
    of segments' end points it is at most the squared distance `_closer` finds from (x, y) to any of them: their
    closest points a + t * ab (0 <= t <= 1) round into the box, and x - that rounds no nearer than the box's edge."""
    dx = max(box[0, k] - x, 0.0, x - box[2, k])
    dy = max(box[1, k] - y, 0.0, y - box[3, k])
    return dx * dx + dy * dy


@compiled(f"Tuple(({PAIRS}, {I1}))({F2}, {F1}, {F1}, {I1}, {I1}, {I1}, {I1}, {F2}, {SEGMENTS}, {F1}, float64, float64, float64)",
          error_model="numpy")
def start_pairs(xy, heading, grid, cell_start, run_lane, run_first, run_stop, run_box, segments, radii, max_heading_error,
                tolerance, reach):
    """Per agent a with a finite pose (xy (A, 2), heading (A,)), in order: the lanes near its grid cell c
    (maps._LaneGrid: the runs k of cell_start[c] to cell_start[c + 1] - 1, segments run_first[k] to
    run_stop[k] - 1 of lane run_lane[k], lanes in STRtree order) whose centerline lies within radii[0] of
    xy[a] and whose heading at the closest segment is within max_heading_error of heading[a], else those
    within radii[1]: the (agent, lane) pairs projected, grouped by agent; and the agents left out because a
    lane lies within tolerance of a radius (GEOS's distance may fall on the other side of it than ours).
    A lane's closest segment is among its runs' wherever it lies within the grid's reach (> radii[1]); runs
    whose box (run_box) lies farther than reach (> radii[1] + tolerance, with a margin for rounding) are passed
    over: they hold no segment that could be kept or put in doubt, nor one closer than those that could; and so
    are the runs whose box lies farther than the lane's closest segment so far (`_box_square`): they hold none
    closer."""
    cells = np.empty(len(xy), dtype=np.int64)
    for a in range(len(xy)):
        finite = math.isfinite(xy[a, 0]) and math.isfinite(xy[a, 1]) and math.isfinite(heading[a])
        cells[a] = _cell(xy[a, 0], xy[a, 1], grid) if finite else int(grid[3] * grid[4])
    size = 0
    for a in range(len(xy)):
        size += cell_start[cells[a] + 1] - cell_start[cells[a]]
    agent, lane = np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64)
    arc, offset, lane_heading, near = np.empty(size), np.empty(size), np.empty(size), np.empty(size, dtype=np.bool_)
    uncertain = np.empty(len(xy), dtype=np.int64)
    count, left_out = 0, 0
    for a in range(len(xy)):
        x, y, c = xy[a, 0], xy[a, 1], cells[a]
        first, doubt, any_near = count, False, False
        k, stop = cell_start[c], cell_start[c + 1]
        while k < stop:
            l = run_lane[k]
            d2, s, t, seen = np.inf, run_first[k], 0.0, False
            while k < stop and run_lane[k] == l:
                square = _box_square(x, y, run_box, k)
                if not square > reach * reach:
                    if not square > d2:  # else no segment of the run is closer than the lane's closest so far
                        d2, s, t = _closer(x, y, run_first[k], run_stop[k], segments, d2, s, t)
                    seen = True
                k += 1
            if not seen:  # every run of the lane passed over
                continue
            r, o, h = _projection(x, y, s, d2, t, segments)
            d = abs(o)
            doubt = doubt or abs(d - radii[0]) <= tolerance or abs(d - radii[1]) <= tolerance
            if d <= radii[1] and abs(_wrap_angle(heading[a] - h)) <= max_heading_error:
                agent[count], lane[count], arc[count], offset[count], lane_heading[count] = a, l, r, o, h
                near[count] = d <= radii[0]
                any_near = any_near or near[count]
                count += 1
        if doubt:
            uncertain[left_out] = a
            left_out += 1
            count = first
        elif any_near:
            kept = first
            for p in range(first, count):
                if near[p]:
                    agent[kept], lane[kept], arc[kept], offset[kept], lane_heading[kept] = agent[p], lane[p], arc[p], offset[p], lane_heading[p]
                    kept += 1
            count = kept
    return ((agent[:count].copy(), lane[:count].copy(), arc[:count].copy(), offset[:count].copy(),
             lane_heading[:count].copy()), uncertain[:left_out].copy())





@compiled(f"{PAIRS}({PAIRS}, {F2}, {I1}, {I1}, {I1}, {I1}, {SEGMENTS})", error_model="numpy")
def with_neighbours(starts, xy, side_start, side, seg_start, seg_count, segments):
    """Start pairs (agent, lane, arc_length, lateral_offset, lane_heading; agent nondecreasing) with, after each
    agent's, the side neighbours of its start lanes (side[side_start[l] : side_start[l + 1]] of lane l, in
    order of its pairs and then of the sides) that are neither among its start lanes nor added for it already,
    projected."""
    agent, lane, arc, offset, lane_heading = starts
    degree = _widest(side_start) if len(side_start) > 1 else 0
    size = len(lane) * (1 + degree)
    out_agent, out_lane = np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64)
    out_arc, out_offset, out_heading = np.empty(size), np.empty(size), np.empty(size)
    count, first = 0, 0
    while first < len(agent):
        last = first
        while last < len(agent) and agent[last] == agent[first]:
            last += 1
        for p in range(first, last):
            out_agent[count], out_lane[count], out_arc[count], out_offset[count], out_heading[count] = (
                agent[p], lane[p], arc[p], offset[p], lane_heading[p])
            count += 1
        group_extra = count
        a = agent[first]
        for p in range(first, last):
            for e in range(side_start[lane[p]], side_start[lane[p] + 1]):
                n = side[e]
                known = False
                for q in range(first, last):
                    known = known or lane[q] == n
                for q in range(group_extra, count):
                    known = known or out_lane[q] == n
                if not known:
                    s, o, h = _project(xy[a, 0], xy[a, 1], n, seg_start, seg_count, segments)
                    out_agent[count], out_lane[count], out_arc[count], out_offset[count], out_heading[count] = a, n, s, o, h
                    count += 1
        first = last
    return (out_agent[:count].copy(), out_lane[:count].copy(), out_arc[:count].copy(), out_offset[:count].copy(),
            out_heading[:count].copy())


@compiled(f"Tuple(({F1}, {F1}, {F1}))({PAIRS}, {F1}, {F1}, {F1}, float64, float64)", error_model="numpy")
def pair_costs(pairs, heading, ahead, lane_length, offset_scale, heading_scale):
    """Per (agent, lane) pair: |heading[agent] - lane_heading| wrapped, the ranking cost |lateral_offset| /
    offset_scale + that / heading_scale, and what of ahead[agent] the rest of the lane (lane_length) leaves
    to cover."""
    agent, lane, arc, offset, lane_heading = pairs
    heading_error, cost, remaining = np.empty(len(agent)), np.empty(len(agent)), np.empty(len(agent))
    for p in range(len(agent)):
        heading_error[p] = abs(_wrap_angle(heading[agent[p]] - lane_heading[p]))
        cost[p] = abs(offset[p]) / offset_scale + heading_error[p] / heading_scale
        remaining[p] = ahead[agent[p]] - (lane_length[lane[p]] - arc[p])
    return heading_error, cost, remaining


CANDIDATES = f"Tuple(({I2}, {F2}, {F3}, {I1}))"  # maps.FrameLanes' arrays, packed: see candidate_rows
ROWS = (f"{I1}, {I1}, {I1}, {I1}, {SEGMENTS}, {F1}, {I1}, {I1}, {F2}, {F1}, {F1}, {I1}, int64, int64, float64, float64, "
        "float64, float64, float64, float64")  # candidate_rows' arguments from side_start on


@njit(inline="always")
def _ahead(speed, horizon_s, min_ahead, margin):
    """np.fmax(min_ahead, margin * np.maximum(speed, 0.0) * horizon_s) of one speed: the metres of lane wanted
    ahead of an agent (min_ahead where that is NaN)."""
    wanted = margin * (speed if speed > 0.0 else 0.0) * horizon_s
    return wanted if wanted > min_ahead else min_ahead


@compiled(f"{CANDIDATES}({PAIRS}, {F2}, {F1}, {F1}, float64, {ROWS})", error_model="numpy")
def candidate_rows(starts, xy, heading, speed, horizon_s, side_start, side, seg_start, seg_count, segments, lane_length,
                   succ_start, succ, points, point_step, point_arc, point_start, max_lanes, num_points, back, offset_scale,
                   heading_scale, near_m, min_ahead, margin):
    """The candidates of the agents at xy (A, 2) with headings and speeds (A,) from their start pairs (grouped by
    agent), each to reach ahead[a] metres past the agent (`_ahead` of its speed over horizon_s, min_ahead,
    margin): the start pairs with their side neighbours (`with_neighbours`), their costs (`pair_costs`), the
    lane sequences from each (`lane_sequences`, at most max_lanes per pair), each sampled at num_points from
    `back` metres behind the agent's projection to ahead[a] beyond it (`sample_sequences`), and the ranked,
    deduplicated max_lanes of each agent (`ranked_candidates`, near_m): maps.FrameLanes' arrays packed in four
    (few arrays to hand back to Python): the rows agent, slot, lane_start and lane_stop (4, C) int64; the rows
    lateral_offset, heading_error and cost (3, C); polyline; lane_index (the lanes of every sequence followed)."""
    ahead = np.empty(len(speed))
    for a in range(len(speed)):
        ahead[a] = _ahead(speed[a], horizon_s, min_ahead, margin)
    pairs = with_neighbours(starts, xy, side_start, side, seg_start, seg_count, segments)
    owner_of_pair, arc_of_pair, offset_of_pair = pairs[0], pairs[2], pairs[3]
    heading_error, cost, remaining = pair_costs(pairs, heading, ahead, lane_length, offset_scale, heading_scale)
    pair, seq_start, seq_lanes = lane_sequences(pairs[1], remaining, succ_start, succ, lane_length, max_lanes)
    count = len(pair)
    owner, seq_cost, start, end = np.empty(count, dtype=np.int64), np.empty(count), np.empty(count), np.empty(count)
    for c in range(count):
        p = pair[c]
        owner[c], seq_cost[c] = owner_of_pair[p], cost[p]
        start[c], end[c] = arc_of_pair[p] - back, arc_of_pair[p] + ahead[owner_of_pair[p]]
    lines = sample_sequences(seq_start, seq_lanes, start, end, points, point_step, point_arc, point_start, num_points)
    kept, slot = ranked_candidates(owner, seq_cost, lines, max_lanes, near_m)
    count = len(kept)
    index, value, polyline = np.empty((4, count), dtype=np.int64), np.empty((3, count)), np.empty((count, num_points, 2))
    for r in range(count):
        k = kept[r]
        p = pair[k]
        index[0, r], index[1, r], index[2, r], index[3, r] = owner[k], slot[r], seq_start[k], seq_start[k + 1]
        for n in range(num_points):  # a loop: an array assignment compiles numba's shape-mismatch error
            polyline[r, n, 0], polyline[r, n, 1] = lines[k, n, 0], lines[k, n, 1]
        value[0, r], value[1, r], value[2, r] = offset_of_pair[p], heading_error[p], cost[p]
    return index, value, polyline, seq_lanes


@compiled(f"Tuple(({CANDIDATES}, {I1}))({F2}, {F1}, {F1}, float64, {F1}, {I1}, {I1}, {I1}, {I1}, {F2}, {F1}, float64, "
          f"float64, float64, {ROWS})", error_model="numpy")
def frame_candidates(xy, heading, speed, horizon_s, grid, cell_start, run_lane, run_first, run_stop, run_box, radii,
                     max_heading_error, tolerance, reach, side_start, side, seg_start, seg_count, segments, lane_length,
                     succ_start, succ, points, point_step, point_arc, point_start, max_lanes, num_points, back, offset_scale,
                     heading_scale, near_m, min_ahead, margin):
    """`start_pairs` on the lane grid and `candidate_rows` from them in one call: the candidates and no agent
    left out; or, where start_pairs leaves agents out (a lane within tolerance of a radius: the STRtree decides
    theirs), no candidates and those agents."""
    starts, uncertain = start_pairs(xy, heading, grid, cell_start, run_lane, run_first, run_stop, run_box, segments, radii,
                                    max_heading_error, tolerance, reach)
    if len(uncertain):
        return (np.empty((4, 0), dtype=np.int64), np.empty((3, 0)), np.empty((0, num_points, 2)),
                np.empty(0, dtype=np.int64)), uncertain
    return candidate_rows(starts, xy, heading, speed, horizon_s, side_start, side, seg_start, seg_count, segments,
                          lane_length, succ_start, succ, points, point_step, point_arc, point_start, max_lanes, num_points,
                          back, offset_scale, heading_scale, near_m, min_ahead, margin), uncertain


@njit(inline="always")
def finite(value, big):
    """np.nan_to_num of one float: NaN 0, +-inf +-big."""
    return 0.0 if value != value else min(max(value, -big), big)


@compiled(f"Tuple(({F2}, {F1}, {F1}))({F3}, {F3}, {F2}, {I1})", error_model="numpy")
def last_poses(positions, velocities, headings, rows):
    """Per k, agent rows[k]'s (-1: none, a NaN pose) position, heading and speed at the last step of positions,
    velocities (A, T, 2) and headings (A, T): the heading, or where it is not finite the direction of the
    np.nan_to_num'd velocity (features.agent_yaw), and that velocity's norm (as np.linalg.norm computes it)."""
    big = np.finfo(np.float64).max
    last = positions.shape[1] - 1
    xy, heading, speed = np.empty((len(rows), 2)), np.empty(len(rows)), np.empty(len(rows))
    for k in range(len(rows)):
        a = rows[k]
        if a < 0:
            xy[k, 0], xy[k, 1], heading[k], speed[k] = np.nan, np.nan, np.nan, np.nan
            continue
        vx, vy = finite(velocities[a, last, 0], big), finite(velocities[a, last, 1], big)
        xy[k, 0], xy[k, 1] = positions[a, last, 0], positions[a, last, 1]
        heading[k] = headings[a, last] if math.isfinite(headings[a, last]) else math.atan2(vy, vx)
        speed[k] = math.sqrt(vx * vx + vy * vy)
    return xy, heading, speed


@compiled(f"Tuple(({CANDIDATES}, {I1}))({F3}, {F3}, {F2}, {I1}, float64, {F1}, {I1}, {I1}, {I1}, {I1}, {F2}, {F1}, float64, "
          f"float64, float64, {ROWS})", error_model="numpy")
def history_candidates(positions, velocities, headings, rows, horizon_s, grid, cell_start, run_lane, run_first, run_stop,
                       run_box, radii, max_heading_error, tolerance, reach, side_start, side, seg_start, seg_count, segments,
                       lane_length, succ_start, succ, points, point_step, point_arc, point_start, max_lanes, num_points, back,
                       offset_scale, heading_scale, near_m, min_ahead, margin):
    """`frame_candidates` at the `last_poses` of agents rows of a history, in one call."""
    xy, heading, speed = last_poses(positions, velocities, headings, rows)
    return frame_candidates(xy, heading, speed, horizon_s, grid, cell_start, run_lane, run_first, run_stop, run_box, radii,
                            max_heading_error, tolerance, reach, side_start, side, seg_start, seg_count, segments,
                            lane_length, succ_start, succ, points, point_step, point_arc, point_start, max_lanes, num_points,
                            back, offset_scale, heading_scale, near_m, min_ahead, margin)
