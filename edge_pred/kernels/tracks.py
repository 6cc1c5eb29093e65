"""The track table's loops (`edge_pred.runtime.tracks`): a frame's observations into their tracks' rings, windows out."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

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


F4 = "float64[:, :, :, ::1]"
PLANE_COLUMNS = (0, 3, 5)  # the state columns of x, y; vx, vy; the fallback's vx, vy (`TrackTable`)


@njit(inline="always")
def gather_window(state, steps, rows, step, planes, headings, valid):
    """The window of the T steps ending at `step` of each row rows[a] of the table (state (R, T, 7), steps
    (R, T): `TrackTable`), each quantity in an array of its own (C-contiguous, as the lanes and features take
    them): planes[p, a, t] (P, A, T, 2), P <= 3, the two state columns from PLANE_COLUMNS[p] (positions,
    velocities, the fallback's velocities), headings[a, t] (A, T) and valid[a, t] (A, T) whether the ring
    holds step - T + 1 + t; NaN where it does not. Inlined into `observe_new_frame`, not compiled on its own."""
    window = steps.shape[1]
    for a in range(len(rows)):
        r = rows[a]
        for t in range(window):
            wanted = step - window + 1 + t
            slot = wanted % window
            held = steps[r, slot] == wanted
            valid[a, t] = held
            headings[a, t] = state[r, slot, 2] if held else np.nan
            for p in range(planes.shape[0]):
                column = PLANE_COLUMNS[p]
                planes[p, a, t, 0] = state[r, slot, column] if held else np.nan
                planes[p, a, t, 1] = state[r, slot, column + 1] if held else np.nan


@compiled(f"Tuple(({F4}, {F2}, {B2}, int64))({F3}, int64[:, ::1], {I1}, {I1}, {F2}, int64, boolean, float64, int64, int64, {I1})")
def observe_new_frame(state, steps, last_step, rows, values, step, derive, dt, drop_after, free_step, stale):
    """A new frame at `step` in one call: its observations into rows (`observe`), then every row unseen for
    more than drop_after steps (last_step below step - drop_after) freed (its last_step free_step), and the
    window of rows ending at `step` (`gather_window`, the fallback's velocities only where derive): its
    planes (2 or 3, K, T, 2), headings (K, T) and valid steps (K, T); and the number of rows freed, written in
    increasing order to the first slots of stale (at least one per row)."""
    observe(state, steps, last_step, rows, values, step, derive, dt)
    count = 0
    for r in range(len(last_step)):
        if last_step[r] < step - drop_after:
            stale[count] = r
            last_step[r] = free_step
            count += 1
    window = steps.shape[1]
    planes = np.empty((3 if derive else 2, len(rows), window, 2))
    headings, valid = np.empty((len(rows), window)), np.empty((len(rows), window), dtype=np.bool_)
    gather_window(state, steps, rows, step, planes, headings, valid)
    return planes, headings, valid, count
