"""The constant-velocity Kalman filter's loops (`edge_pred.baselines`, serve's fallback): the filtered means of
ragged histories, and the fallback's paths and Gaussians from them, per agent in one pass instead of numpy
calls per step."""

from __future__ import annotations

import numpy as np
from numba import njit

from edge_pred.kernels.compile import F2, I1, compiled


GAINS = "Array(float64, 3, 'C', readonly=True)"  # `baselines.filtered_covariances`' cached gains
SIGMAS = "Array(float32, 3, 'C', readonly=True)"  # `baselines.predicted_sigmas`' cached sigmas


@njit(inline="always")
def filtered_mean(hist_pos, hist_vel, a, length, gains, dt, mean, innovation):
    """mean (4,) := agent a's mean after its length - 1 updates: started on its first step (x, y, vx, vy of
    hist_pos, hist_vel (A, T, 2) float32, in float64), then per step t < length predicted by the CV model over dt
    and corrected by gains[t - 1] (4, 4) towards that step (mean + gain (z - mean)); innovation: (4,) scratch."""
    for i in range(2):  # loops, not array expressions: those compile numba's shape-mismatch error (seconds)
        mean[i], mean[i + 2] = np.float64(hist_pos[a, 0, i]), np.float64(hist_vel[a, 0, i])
    for t in range(1, length):
        mean[0] += mean[2] * dt
        mean[1] += mean[3] * dt
        for i in range(2):
            innovation[i] = np.float64(hist_pos[a, t, i]) - mean[i]
            innovation[i + 2] = np.float64(hist_vel[a, t, i]) - mean[i + 2]
        gain = gains[t - 1]
        for i in range(4):
            correction = 0.0
            for j in range(4):
                correction += innovation[j] * gain[i, j]
            mean[i] += correction


@njit(inline="always")
def constant_velocity_path(mean, dt, out):
    """The mean (4,) (x, y, vx, vy) moved on by the CV model one dt per step, in float64, into out (flat x, y
    pairs of the steps, float32)."""
    x, y, vx, vy = mean[0], mean[1], mean[2], mean[3]
    for t in range(len(out) // 2):
        x, y = x + vx * dt, y + vy * dt
        out[2 * t], out[2 * t + 1] = x, y


@compiled(f"{F2}(float32[:, :, ::1], float32[:, :, ::1], {I1}, {GAINS}, float64)")
def filtered_means(hist_pos, hist_vel, length, gains, dt):
    """(A, 4) each agent's mean after its length[a] - 1 updates (`filtered_mean`); gains (U - 1, 4, 4), U >=
    every length."""
    out, innovation = np.empty((hist_pos.shape[0], 4)), np.empty(4)
    for a in range(hist_pos.shape[0]):
        filtered_mean(hist_pos, hist_vel, a, length[a], gains, dt, out[a], innovation)
    return out


@compiled(f"Tuple((float32[:, :, :, ::1], float32[:, :, :, ::1]))(float32[:, :, ::1], float32[:, :, ::1], {I1}, "
          f"{GAINS}, {SIGMAS}, float64, int64)")
def constant_velocity_modes(hist_pos, hist_vel, hist_len, gains, sigmas, dt, steps):
    """The Kalman CV fallback's one mode per agent in one pass: each agent's filtered mean (`filtered_means` of
    its hist_len (A,) steps of hist_pos and hist_vel (A, T, 2) float32, in float64), moved on by the CV model one
    dt per step, as (A, 1, steps, 2) float32 positions, and the sigmas (U, steps, 3) of its number of
    updates (hist_len - 1, clipped to 0 .. U - 1) as (A, 1, steps, 3) float32. gains: (U - 1, 4, 4), U >= every
    hist_len."""
    count = hist_pos.shape[0]
    xy, sigma = np.empty((count, 1, steps, 2), dtype=np.float32), np.empty((count, 1, steps, 3), dtype=np.float32)
    mean, innovation, paths = np.empty(4), np.empty(4), xy.reshape(count, steps * 2)
    for a in range(count):
        filtered_mean(hist_pos, hist_vel, a, hist_len[a], gains, dt, mean, innovation)
        constant_velocity_path(mean, dt, paths[a])
        updates = min(max(hist_len[a] - 1, 0), sigmas.shape[0] - 1)
        for t in range(steps):
            for i in range(3):
                sigma[a, 0, t, i] = sigmas[updates, t, i]
    return xy, sigma
