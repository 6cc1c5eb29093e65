"""The constant-velocity Kalman filter's loops (`edge_pred.baselines`, serve's fallback): the filtered means of
ragged histories, and the fallback's paths and Gaussians from them, per agent in one pass instead of numpy
calls per step."""

from __future__ import annotations

import numpy as np

from edge_pred.kernels.compile import F2, F3, I1, compiled


@compiled(f"{F2}({F3}, {I1}, {F3}, float64)")
def filtered_means(z, length, gains, dt):
    """(A, 4) each agent's mean after its length - 1 updates: started on z[a, 0] (x, y, vx, vy), then per step
    t < length[a] predicted by the CV model over dt and corrected by gains[t - 1] (4, 4) towards z[a, t]
    (mean + gain (z - mean)); gains (U - 1, 4, 4), U >= every length."""
    out, innovation = np.empty((z.shape[0], 4)), np.empty(4)
    for a in range(z.shape[0]):
        for i in range(4):  # loops, not array expressions: those compile numba's shape-mismatch error (seconds)
            out[a, i] = z[a, 0, i]
        for t in range(1, length[a]):
            out[a, 0] += out[a, 2] * dt
            out[a, 1] += out[a, 3] * dt
            for j in range(4):
                innovation[j] = z[a, t, j] - out[a, j]
            gain = gains[t - 1]
            for i in range(4):
                correction = 0.0
                for j in range(4):
                    correction += innovation[j] * gain[i, j]
                out[a, i] += correction
    return out


@compiled(f"Tuple((float32[:, :, :, ::1], float32[:, :, :, ::1]))(float32[:, :, ::1], float32[:, :, ::1], {I1}, "
          "Array(float64, 3, 'C', readonly=True), Array(float32, 3, 'C', readonly=True), float64, int64)")
def constant_velocity_modes(hist_pos, hist_vel, hist_len, gains, sigmas, dt, steps):
    """The Kalman CV fallback's one mode per agent in one pass: each agent's filtered mean (`filtered_means` of
    its hist_len (A,) steps of hist_pos and hist_vel (A, T, 2) float32, in float64), moved on by the CV model one
    dt per step, as (A, 1, steps, 2) float32 positions, and the sigmas (U, steps, 3) of its number of
    updates (hist_len - 1, clipped to 0 .. U - 1) as (A, 1, steps, 3) float32. gains: (U - 1, 4, 4), U >= every
    hist_len."""
    count = hist_pos.shape[0]
    xy, sigma = np.empty((count, 1, steps, 2), dtype=np.float32), np.empty((count, 1, steps, 3), dtype=np.float32)
    mean, innovation = np.empty(4), np.empty(4)
    for a in range(count):
        for i in range(2):
            mean[i], mean[i + 2] = np.float64(hist_pos[a, 0, i]), np.float64(hist_vel[a, 0, i])
        for t in range(1, hist_len[a]):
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
        x, y, vx, vy = mean[0], mean[1], mean[2], mean[3]
        for t in range(steps):
            x, y = x + vx * dt, y + vy * dt
            xy[a, 0, t, 0], xy[a, 0, t, 1] = x, y
        updates = min(max(hist_len[a] - 1, 0), sigmas.shape[0] - 1)
        for t in range(steps):
            for i in range(3):
                sigma[a, 0, t, i] = sigmas[updates, t, i]
    return xy, sigma
