"""The track table's loops (`edge_pred.runtime.tracks`): a frame's observations into their tracks' rings, windows out."""

from __future__ import annotations

import math

import numpy as np

from edge_pred.kernels.compile import B2, F2, F3, I1, compiled


@compiled(f"void({F3}, int64[:, ::1], {I1}, {I1}, {F2}, int64, boolean, float64)")
def observe(state, steps, last_step, rows, values, step, derive, dt):
    """Per object k in turn, its observation values[k] (x, y, heading, vx, vy: (K, 5)) at `step` into its
    track's row rows[k] of the table (state (R, T, 7), steps (R, T), last_step (R,): `TrackTable`), unless the
    row holds that step already or the step is out of the row's window; the velocity derived from the row's
    latest observation before `step` within the window ((p_now - p_prev) / (steps between them x dt), NaN when
    none) when derive or values[k]'s is not finite, and kept beside the frame's for the fallback."""
    window = steps.shape[1]
    slot = step % window
    for k in range(len(rows)):
        r = rows[k]
        if steps[r, slot] == step or step <= last_step[r] - window:
            continue
        x, y, reported_vx, reported_vy = values[k, 0], values[k, 1], values[k, 3], values[k, 4]
        reported = math.isfinite(reported_vx) and math.isfinite(reported_vy)
        vx = vy = np.nan
        if derive or not reported:
            prev = (step - 1) % window
            if steps[r, prev] != step - 1:  # not observed at the step before: the latest held in the window
                prev, latest = -1, -1
                for s in range(window):
                    if step - window < steps[r, s] < step and steps[r, s] > latest:
                        prev, latest = s, steps[r, s]
            if prev >= 0:
                gap = (step - steps[r, prev]) * dt
                vx, vy = (x - state[r, prev, 0]) / gap, (y - state[r, prev, 1]) / gap
        fallback_vx, fallback_vy = (reported_vx, reported_vy) if reported else (vx, vy)
        if not derive:
            vx, vy = fallback_vx, fallback_vy
        state[r, slot, 0], state[r, slot, 1], state[r, slot, 2] = x, y, values[k, 2]
        state[r, slot, 3], state[r, slot, 4], state[r, slot, 5], state[r, slot, 6] = vx, vy, fallback_vx, fallback_vy
        steps[r, slot] = step
        last_step[r] = max(last_step[r], step)


@compiled(f"void({F3}, int64[:, ::1], {I1}, int64, {F3}, {B2})")
def gather_window(state, steps, rows, step, out, valid):
    """The window of the T steps ending at `step` of each row rows[a] of the table (state (R, T, C), steps
    (R, T): `TrackTable`): out[a, t] (A, T, C) the values its ring holds for step - T + 1 + t, valid[a, t]
    (A, T) whether it holds them; NaN where it does not."""
    window = steps.shape[1]
    for a in range(len(rows)):
        r = rows[a]
        for t in range(window):
            wanted = step - window + 1 + t
            slot = wanted % window
            held = steps[r, slot] == wanted
            valid[a, t] = held
            for c in range(state.shape[2]):
                out[a, t, c] = state[r, slot, c] if held else np.nan
