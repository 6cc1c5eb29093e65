"""The output stage's map-frame loops (`edge_pred.runtime`): each mode's lane, predicted path and Gaussians to the map
frame, rounded; the model's modes selected there from its hypotheses (`map_frame_hypotheses`), the fallback's
extrapolated there (`map_frame_constant_velocity`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from edge_pred.kernels.compile import F1, F2, I1, compiled
from edge_pred.kernels.kalman import GAINS, SIGMAS, constant_velocity_path, filtered_mean
from edge_pred.kernels.modes import plan_agent_modes, plan_scratch

F4 = "float64[:, :, :, ::1]"


@njit(inline="always")
def _not_negative(value: float) -> float:
    """np.maximum(value, 0.0): value where value >= 0 (-0.0 included) or value is NaN, else 0.0."""
    return value if value >= 0.0 or value != value else 0.0


@njit(inline="always")
def _rounded(value: float, scale: float) -> float:
    """value rounded as np.round rounds to 1 / scale (np.rint(value * scale) / scale)."""
    return np.rint(value * scale) / scale


@njit(inline="always")
def _map_frame_points(src, dst, c, s, ox, oy, scale):
    """One row's agent-frame points src (flat x, y pairs, float32) to the map frame, rounded, into dst (float64):
    one loop over contiguous pairs, which the compiler vectorises."""
    for k in range(len(src) // 2):
        x, y = np.float64(src[2 * k]), np.float64(src[2 * k + 1])
        dst[2 * k] = _rounded((c * x - s * y) + ox, scale)
        dst[2 * k + 1] = _rounded((s * x + c * y) + oy, scale)


@njit(inline="always")
def _map_frame_gaussians(src, dst, c, s, scale):
    """One row's agent-frame Gaussians src (flat sigma_x, sigma_y, rho triples, float32) rotated by the heading
    (c, s) to the map frame, rounded, into dst (float64): one vectorised loop, as `_map_frame_points`."""
    cc, ss, cs2, cs, c2s2 = c * c, s * s, 2 * c * s, c * s, c * c - s * s
    for k in range(len(src) // 3):
        sx, sy, rho = np.float64(src[3 * k]), np.float64(src[3 * k + 1]), np.float64(src[3 * k + 2])
        cxx, cyy, cxy = sx * sx, sy * sy, rho * sx * sy
        mxx = cc * cxx - cs2 * cxy + ss * cyy
        myy = ss * cxx + cs2 * cxy + cc * cyy
        mxy = cs * (cxx - cyy) + c2s2 * cxy
        msx, msy = math.sqrt(_not_negative(mxx)), math.sqrt(_not_negative(myy))
        spread = msx * msy
        mrho = mxy / spread if spread > 1e-12 else 0.0
        mrho = 1.0 if mrho > 1.0 else (-1.0 if mrho < -1.0 else mrho)  # np.clip, NaN kept
        dst[3 * k], dst[3 * k + 1], dst[3 * k + 2] = _rounded(msx, scale), _rounded(msy, scale), _rounded(mrho, scale)


@njit(inline="always")
def _put_row(src, dst, start):
    """dst[start:start + len(src)] = src, one value at a time (a slice assignment makes a view and may copy)."""
    for j in range(len(src)):
        dst[start + j] = src[j]


@njit(inline="always")
def _mode_lane(first_lane, a, slot, code, used, distinct):
    """A mode's lane as an index into the distinct lanes met so far (used[:distinct], in order of first
    appearance; code maps a lane name's index to its place there, -1 before): the first lane of row a's candidate
    slot (first_lane (A, L)), -1 for none, a slot of -1 or beyond L included. Returns (its index, distinct)."""
    lane = first_lane[a, slot] if 0 <= slot < first_lane.shape[1] else -1
    if lane < 0:
        return -1, distinct
    if code[lane] < 0:
        code[lane], used[distinct] = distinct, lane
        distinct += 1
    return code[lane], distinct


@compiled(f"Tuple(({F4}, {F4}, {F2}, int64[:, ::1], {I1}))(float32[:, :, :, ::1], float32[:, :, :, ::1], int64[:, ::1], "
          f"int64[:, ::1], float32[:, ::1], {I1}, {F2}, {F1}, {F1}, int64[:, ::1], int64, float64, float64)")
def map_frame_modes(xy, sigma, source, lane_index, prob, rows, origin, cos, sin, first_lane, names, scale, prob_scale):
    """The modes of the given rows (R,) of A agents in the map frame, in one pass: mode m of row a repeats
    hypothesis source[a, m] (source (A, K)), whose path xy[a, h] (xy (A, H, T, 2)), Gaussians sigma[a, h]
    (sigma (A, H, T, 3): sigma_x, sigma_y, rho) and candidate lane lane_index[a, h] (lane_index (A, H), -1 for
    none) it takes, with probability prob[a, m] (prob (A, K) float32). Per row, its origin (A, 2) and heading
    (cos, sin (A,)) give the map frame and first_lane (A, L) the first lane of each candidate (indices into
    `names` lane names, -1 for none; -1 too for a candidate of -1 or beyond L).

    Returns the paths (R, K, T, 2) and Gaussians (R, K, T, 3) in the map frame, rounded as np.round to
    1 / scale (float64), the probabilities (R, K) float64 rounded to 1 / prob_scale, each mode's lane (R, K)
    int64 as an index into the distinct lanes returned last (indices into the names, in order of first
    appearance), -1 for none. Each row's K modes are gathered from their hypotheses into one run (K T points),
    then mapped in one vectorised loop (rounding included) for the paths and one for the Gaussians: a loop of
    K T iterations leaves fewer to its scalar remainder than K loops of T."""
    count, modes, hyps, steps = len(rows), source.shape[1], xy.shape[1], xy.shape[2]
    out_xy, out_sigma = np.empty((count, modes, steps, 2)), np.empty((count, modes, steps, 3))
    out_prob, out_lane = np.empty((count, modes)), np.empty((count, modes), dtype=np.int64)
    code = np.full(names, -1, dtype=np.int64)
    used = np.empty(count * modes, dtype=np.int64)
    distinct = 0
    # one flat run per path, one per row's modes (explicit sizes: a reshape of 0 rows cannot infer them)
    src_xy, src_sigma = xy.reshape(xy.shape[0] * hyps, steps * 2), sigma.reshape(sigma.shape[0] * hyps, steps * 3)
    dst_xy, dst_sigma = out_xy.reshape(count, modes * steps * 2), out_sigma.reshape(count, modes * steps * 3)
    points, spreads = np.empty(modes * steps * 2, dtype=np.float32), np.empty(modes * steps * 3, dtype=np.float32)
    for i in range(count):
        a = rows[i]
        for m in range(modes):
            h = source[a, m]
            _put_row(src_xy[a * hyps + h], points, m * steps * 2)
            _put_row(src_sigma[a * hyps + h], spreads, m * steps * 3)
            out_prob[i, m] = _rounded(np.float64(prob[a, m]), prob_scale)
            out_lane[i, m], distinct = _mode_lane(first_lane, a, lane_index[a, h], code, used, distinct)
        _map_frame_points(points, dst_xy[i], cos[a], sin[a], origin[a, 0], origin[a, 1], scale)
        _map_frame_gaussians(spreads, dst_sigma[i], cos[a], sin[a], scale)
    return out_xy, out_sigma, out_prob, out_lane, used[:distinct]


@njit(inline="always")
def _drawn_points(mu, sigma, z, out, start):
    """One drawn mode's path (`edge_pred.prediction.select_modes`) into out[start:] (flat x, y pairs, float32): the
    means mu (flat pairs, float32) moved by the Gaussians sigma (flat sigma_x, sigma_y, rho triples, float32) at the
    normal pair z (2,), in the dtypes numpy's expression takes (float32 rho terms, float64 offsets, a float32
    result)."""
    z0, z1 = z[0], z[1]
    for t in range(len(mu) // 2):
        sx, sy, rho = sigma[3 * t], sigma[3 * t + 1], sigma[3 * t + 2]
        spread = np.float32(1.0) - rho * rho
        spread = np.float32(0.0) if spread < 0.0 else (np.float32(1.0) if spread > 1.0 else spread)  # np.clip, NaN kept
        dy = np.float64(sy) * (np.float64(rho) * z0 + np.float64(np.sqrt(spread)) * z1)
        out[start + 2 * t] = np.float32(np.float64(mu[2 * t]) + np.float64(sx) * z0)
        out[start + 2 * t + 1] = np.float32(np.float64(mu[2 * t + 1]) + dy)


NORMALS = "Array(float64, 2, 'C', readonly=True)"  # `edge_pred.prediction.normal_pairs`' cached draws


@compiled(f"Tuple(({F4}, {F4}, {F2}, int64[:, ::1], {I1}))(float32[:, :, :, ::1], float32[:, :, :, ::1], float32[:, ::1], "
          f"int64[:, ::1], int64, {NORMALS}, {I1}, {F2}, {F1}, int64[:, ::1], int64, float64, float64)")
def map_frame_hypotheses(mu, sigma, prob, lane_index, k, z, rows, origin, yaw, first_lane, names, scale, prob_scale):
    """`map_frame_modes` of `edge_pred.prediction.select_modes`' k modes (1 <= k <= MAX_PLAN_MODES), straight from A
    agents' H hypotheses (mu (A, H, T, 2), sigma (A, H, T, 3), prob (A, H), lane_index (A, H)) in one pass: every
    agent's modes planned (`kernels.modes.mode_plan`), each row's modes gathered into one run as there, each drawn
    mode's path drawn over its copy with its normal pair of z (D, 2),
    D at least the number of drawn modes (A (k - 1) at most), in the draw's own dtypes, each row's heading given by
    its yaw (A,) (its cosine and sine by libm, as numpy's); the same arrays, bit for bit."""
    agents, hyps, steps = mu.shape[0], mu.shape[1], mu.shape[2]
    source, mode_prob = np.empty((agents, k), dtype=np.int64), np.empty((agents, k), dtype=np.float32)
    draw, scratch = np.empty((agents, k), dtype=np.int64), plan_scratch(k)
    drawn = 0
    for a in range(agents):
        drawn = plan_agent_modes(prob[a], k, drawn, source[a], mode_prob[a], draw[a], scratch)
    if drawn > len(z):
        raise ValueError("fewer normal pairs than drawn modes")
    count = len(rows)
    out_xy, out_sigma = np.empty((count, k, steps, 2)), np.empty((count, k, steps, 3))
    out_prob, out_lane = np.empty((count, k)), np.empty((count, k), dtype=np.int64)
    code = np.full(names, -1, dtype=np.int64)
    used = np.empty(count * k, dtype=np.int64)
    distinct = 0
    src_xy, src_sigma = mu.reshape(agents * hyps, steps * 2), sigma.reshape(agents * hyps, steps * 3)
    dst_xy, dst_sigma = out_xy.reshape(count, k * steps * 2), out_sigma.reshape(count, k * steps * 3)
    points, spreads = np.empty(k * steps * 2, dtype=np.float32), np.empty(k * steps * 3, dtype=np.float32)
    for i in range(count):
        a = rows[i]
        for m in range(k):
            h = source[a, m]
            _put_row(src_xy[a * hyps + h], points, m * steps * 2)
            _put_row(src_sigma[a * hyps + h], spreads, m * steps * 3)
            out_prob[i, m] = _rounded(np.float64(mode_prob[a, m]), prob_scale)
            out_lane[i, m], distinct = _mode_lane(first_lane, a, lane_index[a, h], code, used, distinct)
        for m in range(k):  # apart: in the loop above, the draw's branch keeps the copies from vectorising (1.35x)
            if draw[a, m] >= 0:
                h = source[a, m]
                _drawn_points(src_xy[a * hyps + h], src_sigma[a * hyps + h], z[draw[a, m]], points, m * steps * 2)
        c, s = math.cos(yaw[a]), math.sin(yaw[a])
        _map_frame_points(points, dst_xy[i], c, s, origin[a, 0], origin[a, 1], scale)
        _map_frame_gaussians(spreads, dst_sigma[i], c, s, scale)
    return out_xy, out_sigma, out_prob, out_lane, used[:distinct]


@compiled(f"Tuple(({F4}, {F4}, {F2}, int64[:, ::1], {I1}))(float32[:, :, ::1], float32[:, :, ::1], {I1}, {GAINS}, {SIGMAS}, "
          f"float64, {I1}, {F2}, {F1}, float64, float64)")
def map_frame_constant_velocity(hist_pos, hist_vel, hist_len, gains, sigmas, dt, rows, origin, yaw, scale, prob_scale):
    """`map_frame_hypotheses` of the Kalman CV fallback's one mode per agent (`kernels.kalman.constant_velocity_modes`
    of the same arguments, its steps those of sigmas (U, T, 3), as one hypothesis of probability 1) in one pass,
    each path extrapolated where it is mapped: the same arrays, bit for bit (probability 1, no lane)."""
    count, steps = len(rows), sigmas.shape[1]
    out_xy, out_sigma = np.empty((count, 1, steps, 2)), np.empty((count, 1, steps, 3))
    out_prob, out_lane = np.full((count, 1), _rounded(1.0, prob_scale)), np.full((count, 1), -1, dtype=np.int64)
    dst_xy, dst_sigma = out_xy.reshape(count, steps * 2), out_sigma.reshape(count, steps * 3)
    spreads = sigmas.reshape(sigmas.shape[0], steps * 3)
    mean, innovation, path = np.empty(4), np.empty(4), np.empty(steps * 2, dtype=np.float32)
    for i in range(count):
        a = rows[i]
        c, s = math.cos(yaw[a]), math.sin(yaw[a])
        filtered_mean(hist_pos, hist_vel, a, hist_len[a], gains, dt, mean, innovation)
        constant_velocity_path(mean, dt, path)
        _map_frame_points(path, dst_xy[i], c, s, origin[a, 0], origin[a, 1], scale)
        _map_frame_gaussians(spreads[min(max(hist_len[a] - 1, 0), sigmas.shape[0] - 1)], dst_sigma[i], c, s, scale)
    return out_xy, out_sigma, out_prob, out_lane, np.empty(0, dtype=np.int64)
