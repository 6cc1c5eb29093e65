"""Compiled loops (numba) of the lane lookup, the features and the published paths: one pass over the rows
instead of many small numpy calls.

Each kernel computes the same float64 operations in the same order as the numpy expressions it replaced
(no fast-math, so no reassociation or fused multiply-add), and so gives the same bits: tests/test_maps.py
compares the lookup with its per-lane reference, tests/test_kernels.py the others with those expressions.
Transcendental functions (cos, sin, atan2) stay in numpy, whose results numba's need not match bit for
bit. Signatures are explicit, so every kernel is compiled (or loaded from numba's on-disk cache) at
import, never during a frame.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_F1, _F2, _F3 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]"  # C-contiguous arrays, as numba spells them
_I1, _B2 = "int64[::1]", "boolean[:, ::1]"


def _compiled(signature: str, **options):
    """njit for one signature, compiled at import: loaded from numba's on-disk cache where one can be written
    (NUMBA_CACHE_DIR, next to this file, or ~/.cache), else compiled afresh at each start (all kernels: about
    8 s of CPU on the 2-core machine) in a read-only install with no home and no NUMBA_CACHE_DIR."""
    def compile_(fn):
        try:
            return njit(signature, cache=True, nogil=True, **options)(fn)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return njit(signature, nogil=True, **options)(fn)
    return compile_


@_compiled(f"Tuple(({_F1}, {_F1}, {_I1}))({_I1}, {_I1}, {_F2}, {_I1}, {_I1}, {_F1}, {_F1}, {_F1}, {_F1}, {_F1})")
def project_pairs(agent, lane, xy, seg_start, seg_count, ax, ay, abx, aby, denom):
    """Per (agent, lane) pair p: the closest segment of lane[p] to point xy[agent[p]] (xy: (A, 2); the first of
    equally close ones), the clipped parameter t along it and the signed distance (left positive)."""
    pairs = len(lane)
    t_best, signed, seg_best = np.empty(pairs), np.empty(pairs), np.empty(pairs, dtype=np.int64)
    for p in range(pairs):
        x, y = xy[agent[p], 0], xy[agent[p], 1]
        first = seg_start[lane[p]]
        best_d2, best_s, best_t = np.inf, first, 0.0
        for s in range(first, first + seg_count[lane[p]]):
            t = min(max(((x - ax[s]) * abx[s] + (y - ay[s]) * aby[s]) / denom[s], 0.0), 1.0)
            gx, gy = x - (ax[s] + t * abx[s]), y - (ay[s] + t * aby[s])
            d2 = gx * gx + gy * gy
            if d2 < best_d2:
                best_d2, best_s, best_t = d2, s, t
        cross = abx[best_s] * (y - ay[best_s]) - aby[best_s] * (x - ax[best_s])
        t_best[p], seg_best[p], signed[p] = best_t, best_s, math.copysign(math.sqrt(best_d2), cross)
    return t_best, signed, seg_best


@_compiled(f"{_F3}({_F1}, {_F1}, {_F1}, {_F2}, {_I1}, {_I1}, int64)")
def sample_rows(start, stop, xp, fp, first, sizes, num):
    """Per row r: `num` arc lengths np.linspace(start[r], stop[r], num) and np.interp of the x and y of
    fp (2, M) at them over xp[first[r] : first[r] + sizes[r]] (nondecreasing): (R, num, 2)."""
    rows = len(start)
    out = np.empty((rows, num, 2))
    for r in range(rows):
        delta = stop[r] - start[r]
        step = delta / (num - 1)
        lo_row, last = first[r], first[r] + sizes[r] - 1
        for k in range(num):
            if k == num - 1:
                x = stop[r]
            elif step == 0.0:  # np.linspace's path for subnormal steps
                x = k / (num - 1) * delta + start[r]
            else:
                x = k * step + start[r]
            lo, hi = lo_row, last + 1  # the last index whose xp <= x, or lo_row where none is
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if xp[mid] <= x:
                    lo = mid
                else:
                    hi = mid
            x0 = xp[lo]
            for c in range(2):
                f0 = fp[c, lo]
                if lo == last or x <= x0:
                    out[r, k, c] = f0
                else:
                    out[r, k, c] = (fp[c, lo + 1] - f0) / (xp[lo + 1] - x0) * (x - x0) + f0
    return out


@_compiled(f"{_F3}({_F3}, {_I1}, int64)")
def resample_rows(points, sizes, num):
    """Per row r: the polyline points[r, :sizes[r]] resampled to `num` points equally spaced along its arc
    length (np.linspace and np.interp; its first point where its length is 0): (R, num, 2)."""
    rows, width = points.shape[0], points.shape[1]
    cumlen = np.empty(rows * width)
    fp = np.empty((2, rows * width))
    total, first = np.empty(rows), np.empty(rows, dtype=np.int64)
    for r in range(rows):
        base = r * width
        first[r] = base
        length = 0.0
        for i in range(width):
            if i > 0:
                dx, dy = points[r, i, 0] - points[r, i - 1, 0], points[r, i, 1] - points[r, i - 1, 1]
                length += math.sqrt(dx * dx + dy * dy)
            cumlen[base + i] = length
            fp[0, base + i], fp[1, base + i] = points[r, i, 0], points[r, i, 1]
        total[r] = length
    out = sample_rows(np.zeros(rows), total, cumlen, fp, first, sizes, num)
    for r in range(rows):
        if total[r] <= 0.0:
            for k in range(num):
                out[r, k, 0], out[r, k, 1] = points[r, 0, 0], points[r, 0, 1]
    return out


@_compiled(f"void({_F3}, {_F3}, {_B2}, {_F2}, {_F1}, {_F1}, float32[:, :, ::1], float32[:, :, ::1], {_I1})")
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


@_compiled(f"Tuple((int64[:, ::1], {_F2}))({_F2}, int64)")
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


@njit(inline="always")
def _not_negative(value: float) -> float:
    """np.maximum(value, 0.0): value where value >= 0 (-0.0 included) or value is NaN, else 0.0."""
    return value if value >= 0.0 or value != value else 0.0


@_compiled(f"Tuple((float64[:, :, :, ::1], float64[:, :, :, ::1]))(float32[:, :, :, ::1], float32[:, :, :, ::1], {_I1}, "
           f"{_F2}, {_F1}, {_F1}, float64)")
def map_frame_paths(xy, sigma, rows, origin, cos, sin, scale):
    """Agent-frame paths xy (A, H, T, 2) and Gaussians sigma (A, H, T, 3: sigma_x, sigma_y, rho) of the given
    rows, in the map frame of each row's origin (R, 2) and heading (cos, sin), rounded as np.round to
    1 / scale: (R, H, T, 2) and (R, H, T, 3) float64."""
    modes, steps = xy.shape[1], xy.shape[2]
    out_xy, out_sigma = np.empty((len(rows), modes, steps, 2)), np.empty((len(rows), modes, steps, 3))
    for i in range(len(rows)):
        a = rows[i]
        c, s = cos[i], sin[i]
        cc, ss, cs2, cs, c2s2 = c * c, s * s, 2 * c * s, c * s, c * c - s * s
        for h in range(modes):
            for t in range(steps):
                x, y = np.float64(xy[a, h, t, 0]), np.float64(xy[a, h, t, 1])
                out_xy[i, h, t, 0] = np.rint(((c * x - s * y) + origin[i, 0]) * scale) / scale
                out_xy[i, h, t, 1] = np.rint(((s * x + c * y) + origin[i, 1]) * scale) / scale
                sx, sy, rho = np.float64(sigma[a, h, t, 0]), np.float64(sigma[a, h, t, 1]), np.float64(sigma[a, h, t, 2])
                cxx, cyy, cxy = sx * sx, sy * sy, rho * sx * sy
                mxx = cc * cxx - cs2 * cxy + ss * cyy
                myy = ss * cxx + cs2 * cxy + cc * cyy
                mxy = cs * (cxx - cyy) + c2s2 * cxy
                msx, msy = math.sqrt(_not_negative(mxx)), math.sqrt(_not_negative(myy))
                spread = msx * msy
                mrho = mxy / spread if spread > 1e-12 else 0.0
                mrho = 1.0 if mrho > 1.0 else (-1.0 if mrho < -1.0 else mrho)  # np.clip, NaN kept
                out_sigma[i, h, t, 0] = np.rint(msx * scale) / scale
                out_sigma[i, h, t, 1] = np.rint(msy * scale) / scale
                out_sigma[i, h, t, 2] = np.rint(mrho * scale) / scale
    return out_xy, out_sigma


MAX_SEQUENCE_LANES = 12  # a lane sequence stops growing at this many lanes


@_compiled(f"Tuple(({_I1}, {_I1}, {_I1}))({_I1}, {_F1}, {_I1}, {_I1}, {_F1}, int64)")
def lane_sequences(start, remaining, succ_start, succ, length, max_sequences):
    """Per pair p, the lane sequences from lane start[p] along successors (succ[succ_start[l] :
    succ_start[l + 1]] of lane l, in their order; none already in the sequence) until remaining[p] minus the
    lengths of the lanes added is no longer positive, depth first, at most max_sequences: the pair of each
    sequence (C,), where each starts in `lanes` (C + 1,), and the lanes of all of them, concatenated."""
    degree = max(1, int(np.max(np.diff(succ_start)))) if len(succ_start) > 1 else 1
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
                    if not (stack_seq[top, :depth] == succ[e]).any():
                        picked[n] = succ[e]
                        n += 1
            if n == 0:
                pair_of[count] = p
                lanes[offsets[count] : offsets[count] + depth] = stack_seq[top, :depth]
                offsets[count + 1] = offsets[count] + depth
                count += 1
                found += 1
                continue
            row = stack_seq[top, :depth].copy()
            for k in range(n - 1, -1, -1):
                stack_seq[top, :depth] = row
                stack_seq[top, depth] = picked[k]
                stack_depth[top], stack_left[top] = depth + 1, left - length[picked[k]]
                top += 1
    return pair_of[:count].copy(), offsets[: count + 1].copy(), lanes[: offsets[count]].copy()


@njit(inline="always")
def _mean(values):
    """values.mean() as numpy sums up to 128 values: in turn below 8, else in eight interleaved partial sums
    added pairwise, then the rest in turn."""
    n = len(values)
    if n < 8:
        total = 0.0
        for v in values:
            total += v
        return total / n
    r = values[:8].copy()
    body = n - n % 8
    for i in range(8, body, 8):
        r += values[i : i + 8]
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    for i in range(body, n):
        total += values[i]
    return total / n


@njit(inline="always")
def _mean_distance(lines, i, j, stride):
    """np.sqrt(((lines[i, ::stride] - lines[j, ::stride]) ** 2).sum(-1)).mean() of lines (C, N, 2)."""
    d = np.empty((lines.shape[1] - 1) // stride + 1)
    for p in range(len(d)):
        dx, dy = lines[i, p * stride, 0] - lines[j, p * stride, 0], lines[i, p * stride, 1] - lines[j, p * stride, 1]
        d[p] = math.sqrt(dx * dx + dy * dy)
    return _mean(d)


@_compiled(f"Tuple(({_I1}, {_I1}))({_F3}, {_I1}, {_I1}, int64, float64)")
def drop_near_duplicates(lines, ranked, group_start, max_lanes, near_m):
    """Per group g of ranked[group_start[g] : group_start[g + 1]] (indices into lines (C, 41, 2), best first):
    those kept greedily, each farther than near_m on average (every 4th point) from every one kept before
    it, at most max_lanes: all kept indices, concatenated, and where each group's start (G + 1,)."""
    kept = np.empty(len(ranked), dtype=np.int64)
    kept_start = np.zeros(len(group_start), dtype=np.int64)
    count = 0
    for g in range(len(group_start) - 1):
        first = count
        for r in range(group_start[g], group_start[g + 1]):
            if count - first == max_lanes:
                break
            far = True
            for k in range(first, count):
                if not _mean_distance(lines, ranked[r], kept[k], 4) > near_m:
                    far = False
                    break
            if far:
                kept[count] = ranked[r]
                count += 1
        kept_start[g + 1] = count
    return kept[:count].copy(), kept_start


@_compiled(f"Tuple(({_I1}, {_I1}))({_I1}, {_I1}, {_I1}, {_I1})")
def neighbour_pairs(agent, lane, side_start, side):
    """The (agent, lane) pairs to add to start pairs (agent nondecreasing: each agent's pairs together): for
    each pair in order, the side neighbours of its lane (side[side_start[l] : side_start[l + 1]] of lane l,
    in order) that are neither among its agent's start lanes nor added for it already."""
    degree = int(np.max(np.diff(side_start))) if len(side_start) > 1 else 0
    extra_agent, extra_lane = np.empty(degree * len(lane), dtype=np.int64), np.empty(degree * len(lane), dtype=np.int64)
    count, first = 0, 0
    while first < len(agent):
        last = first
        while last < len(agent) and agent[last] == agent[first]:
            last += 1
        group_extra = count
        for p in range(first, last):
            for e in range(side_start[lane[p]], side_start[lane[p] + 1]):
                n = side[e]
                known = False
                for q in range(first, last):
                    known = known or lane[q] == n
                for q in range(group_extra, count):
                    known = known or extra_lane[q] == n
                if not known:
                    extra_agent[count], extra_lane[count] = agent[first], n
                    count += 1
        first = last
    return extra_agent[:count].copy(), extra_lane[:count].copy()


MAX_DECIMAL_UNITS = 1e15  # |value| * 10**decimals under this: at most 15 significant digits, printed exactly
MAX_FIXED_DECIMALS = 5  # orjson writes magnitudes under 1e-5 with an exponent (1e-6), this writes none


@njit(inline="always", error_model="numpy")
def _write_decimal(out, n, value, scale, decimals):
    """Writes value at out[n:] as orjson prints it, its shortest form ("-0.0", "12.0", "12.345", "0.05"),
    where value is the float64 nearest to a whole number of 1 / scale = 10**-decimals, fewer than
    MAX_DECIMAL_UNITS of them: returns the end; else -1 (NaN, +-inf, a finer or a huge value)."""
    magnitude = abs(value)
    units = np.rint(magnitude * scale)
    if not (units < MAX_DECIMAL_UNITS and units / scale == magnitude):
        return -1
    if math.copysign(1.0, value) < 0.0:
        out[n] = 45  # "-"
        n += 1
    whole = np.int64(math.floor(magnitude))  # exact: magnitude is within 1e-4 units of its decimal
    fraction = np.int64(units) - whole * np.int64(scale)
    width, rest = 1, whole // 10
    while rest > 0:
        width += 1
        rest //= 10
    for i in range(n + width - 1, n - 1, -1):
        out[i] = 48 + whole % 10
        whole //= 10
    n += width
    out[n] = 46  # "."
    n += 1
    places = max(decimals, 1)
    while places > 1 and fraction % 10 == 0:  # the fraction's trailing zeros, one digit kept
        fraction //= 10
        places -= 1
    for i in range(n + places - 1, n - 1, -1):
        out[i] = 48 + fraction % 10
        fraction //= 10
    return n + places


@_compiled(f"Tuple((uint8[::1], {_I1}))({_F3}, int64)", error_model="numpy")
def decimal_json_lists(values, decimals):
    """Per m, values[m] (M, R, C) as the JSON text orjson writes for it, [[v, ...], ...], where each value is
    a whole number of 10**-decimals (_write_decimal; decimals 0 to MAX_FIXED_DECIMALS): the texts,
    concatenated, and where each ends (M,). The text of an m with any other value, or of every m for other
    decimals, is empty, for orjson to write that array instead."""
    count, rows, cols = values.shape
    if not 0 <= decimals <= MAX_FIXED_DECIMALS:
        return np.empty(0, dtype=np.uint8), np.zeros(count, dtype=np.int64)
    scale = 10.0**decimals
    value_width = 19  # sign, 15 digits, point, one more digit (decimals 0: "12.0"), comma
    out = np.empty(count * (rows * (cols * value_width + 2) + 2), dtype=np.uint8)
    ends = np.empty(count, dtype=np.int64)
    n = 0
    for m in range(count):
        start = n
        out[n] = 91  # "["
        n += 1
        for r in range(rows):
            out[n] = 91
            n += 1
            for c in range(cols):
                n = _write_decimal(out, n, values[m, r, c], scale, decimals)
                if n < 0:
                    break
                out[n] = 44  # ","
                n += 1
            if n < 0:
                break
            out[n - 1] = 93  # "]" over the last comma
            out[n] = 44
            n += 1
        if n < 0:
            n = start
        else:
            out[n - 1] = 93
        ends[m] = n
    return out[:n], ends
