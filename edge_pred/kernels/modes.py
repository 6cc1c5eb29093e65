"""The top-K mode selection's loops (`edge_pred.prediction.select_modes`): which hypothesis each mode takes,
with what probability, and which modes are drawn, for every agent in one compiled pass (`mode_plan`), and the
modes' paths and Gaussians gathered from their hypotheses in another (`gather_modes`), their lanes in a third
(`gather_lanes`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from edge_pred.kernels.compile import F2, compiled

MAX_PLAN_MODES = 128  # numpy's PW_BLOCKSIZE: up to it, numpy's pairwise sum of a row is the one below


@njit(inline="always")
def _before(p: float, q: float) -> bool:
    """Whether p sorts before q in np.argsort(-prob, kind="stable"): larger first, NaN last, ties in order."""
    return p > q or (q != q and p == p)


@njit
def _row_sum(values: np.ndarray) -> np.float32:
    """np.sum of float32 values (n <= MAX_PLAN_MODES) as numpy adds a row: its pairwise summation, in float32."""
    n = len(values)
    if n < 8:
        total = np.float32(0.0)
        for i in range(n):
            total += values[i]
        return total
    r = values[:8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += values[i + j]
        i += 8
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        total += values[i]
        i += 1
    return total


@njit(inline="always")
def _insert(order: np.ndarray, n: int, index: int, keys: np.ndarray) -> None:
    """Puts index at order[n], then moves it up past the entries it sorts before (_before of keys)."""
    j = n
    while j > 0 and _before(keys[index], keys[order[j - 1]]):
        order[j] = order[j - 1]
        j -= 1
    order[j] = index


@njit(inline="always")
def plan_agent_modes(keys, k, drawn, source, out_prob, draw, scratch):
    """One agent's k modes of `mode_plan` from its hypotheses' probabilities keys (H,), H >= 1 (float32 or
    float64, read as float64), in their final order into source, out_prob and draw (k,), its drawn modes
    numbered from drawn on; returns drawn plus their number. scratch: `plan_scratch(k)`."""
    rows, mode_prob = scratch
    top, resort, mode_source, mode_draw = rows[0], rows[1], rows[2], rows[3]
    n, positive = 0, 0
    for h in range(len(keys)):
        positive += 1 if keys[h] > 0.0 else 0
        if n < k:
            _insert(top, n, h, keys)
            n += 1
        elif _before(keys[h], keys[top[k - 1]]):
            _insert(top, k - 1, h, keys)
    kept = min(max(positive, 1), k)
    for m in range(k):
        slot = m % kept
        p = np.float64(keys[top[slot]])
        p = p if p >= 1e-6 or p != p else 1e-6  # np.maximum(p, 1e-6)
        mode_source[m] = top[slot]
        mode_prob[m] = np.float32(p / np.float64((k - slot + kept - 1) // kept))
        mode_draw[m] = -1 if m < kept else drawn + m - kept
    total = _row_sum(mode_prob)
    for m in range(k):
        mode_prob[m] = mode_prob[m] / total
        _insert(resort, m, m, mode_prob)
    for j in range(k):
        source[j], out_prob[j], draw[j] = mode_source[resort[j]], mode_prob[resort[j]], mode_draw[resort[j]]
    return drawn + k - kept


@njit(inline="always")
def plan_scratch(k):
    """The working rows of `plan_agent_modes` for k modes."""
    return np.empty((4, k), dtype=np.int64), np.empty(k, dtype=np.float32)


@compiled(f"Tuple((int64[:, ::1], float32[:, ::1], int64[:, ::1], int64))({F2}, int64)")
def mode_plan(prob, k):
    """Per agent of prob (A, H), H >= 1, the k <= MAX_PLAN_MODES modes of `edge_pred.prediction.select_modes` in their final
    order: the hypothesis each takes (A, k), its probability (A, k) float32, and for a drawn mode the index of
    its normal pair among the drawn modes (agent then mode order, before the final sort), -1 for a kept one
    (A, k); and the number of drawn modes."""
    count = prob.shape[0]
    source, out_prob = np.empty((count, k), dtype=np.int64), np.empty((count, k), dtype=np.float32)
    draw = np.empty((count, k), dtype=np.int64)
    scratch = plan_scratch(k)
    drawn = 0
    for a in range(count):
        drawn = plan_agent_modes(prob[a], k, drawn, source[a], out_prob[a], draw[a], scratch)
    return source, out_prob, draw, drawn


@njit(inline="always")
def _copy_rows(rows, out, source, hyps):
    """out[a * k + m] = rows[a * hyps + source[a, m]], one contiguous row at a time."""
    k = source.shape[1]
    for a in range(source.shape[0]):
        for m in range(k):
            src, dst = rows[a * hyps + source[a, m]], out[a * k + m]
            for j in range(len(src)):
                dst[j] = src[j]


F4 = "float32[:, :, :, ::1]"


@compiled(f"Tuple(({F4}, {F4}))({F4}, {F4}, int64[:, ::1])")
def gather_modes(mu, sigma, source):
    """Each agent's modes taken from the hypotheses source (A, k) names: mu (A, H, T, 2) and sigma (A, H, T, 3)
    of those hypotheses as (A, k, T, 2) and (A, k, T, 3) float32."""
    count, k = source.shape
    hyps, steps = mu.shape[1], mu.shape[2]
    xy = np.empty((count, k, steps, mu.shape[3]), dtype=np.float32)
    out_sigma = np.empty((count, k, steps, sigma.shape[3]), dtype=np.float32)
    path, spread = steps * mu.shape[3], steps * sigma.shape[3]  # one row's values
    _copy_rows(mu.reshape(count * hyps, path), xy.reshape(count * k, path), source, hyps)
    _copy_rows(sigma.reshape(count * hyps, spread), out_sigma.reshape(count * k, spread), source, hyps)
    return xy, out_sigma


@compiled("int64[:, ::1](int64[:, ::1], int64[:, ::1])")
def gather_lanes(lane_index, source):
    """Each agent's modes' lanes, lane_index (A, H) of the hypotheses source (A, k) names: (A, k) int64 (as
    np.take_along_axis, 5x faster at 64 agents)."""
    lanes = np.empty(source.shape, dtype=np.int64)
    for a in range(source.shape[0]):
        for m in range(source.shape[1]):
            lanes[a, m] = lane_index[a, source[a, m]]
    return lanes
