"""The constant-velocity Kalman filter's loops (`edge_pred.baselines`, serve's fallback): the filtered means of
ragged histories and their extrapolation, per agent in one pass instead of numpy calls per step."""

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


@compiled(f"float32[:, :, ::1]({F2}, float64, int64)")
def extrapolated_positions(mean, dt, steps):
    """(A, steps, 2) float32 positions of each agent's mean (A, 4: x, y, vx, vy) moved on by the CV model, one
    dt per step."""
    out = np.empty((mean.shape[0], steps, 2), dtype=np.float32)
    for a in range(mean.shape[0]):
        x, y, vx, vy = mean[a, 0], mean[a, 1], mean[a, 2], mean[a, 3]
        for t in range(steps):
            x, y = x + vx * dt, y + vy * dt
            out[a, t, 0], out[a, t, 1] = x, y
    return out
