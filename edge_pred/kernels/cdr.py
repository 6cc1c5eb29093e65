"""The Autoware interface's loops (`edge_pred.runtime.autoware.messages`): predicted paths laid out as the
CDR of PredictedPath sequences, straight into the PredictedObjects payload.

Every value is copied as its bits (float64 as uint64, float32 as uint32), so the bytes are those numpy
writes for the same arrays."""

from __future__ import annotations

import numpy as np
from numba import njit

from edge_pred.kernels.compile import I1, compiled

U1, U3, U4 = "uint64[::1]", "uint64[:, :, ::1]", "uint64[:, :, :, ::1]"
LOW_32 = np.uint64(0xFFFFFFFF)


@njit(inline="always")
def _put_u64(out, word, bits):
    """Writes bits at the uint32 words out[word:word + 2], little endian."""
    out[word] = np.uint32(bits & LOW_32)
    out[word + 1] = np.uint32(bits >> np.uint64(32))


@compiled(f"void(uint32[::1], {I1}, {U4}, {U1}, {U3}, {U3}, boolean[:, :, ::1], {U1}, {U1}, uint32[:, ::1], int64)")
def write_predicted_paths(out, at, xy, z, half_sin, half_cos, moving, start_sin, start_cos, confidence, time_step_ns):
    """Writes each row's `predicted_paths` sequence at the uint32 word at[r] of out (a payload's bytes, which
    the sequence starts 8-aligned in, CDR counting from the header's end): its length H, then per path its
    length T, T poses (x, y, z, orientation (0, 0, sin, cos) of the half heading), time_step (0 s,
    time_step_ns) and confidence, without padding. xy (R, H, T, 2), z (R,), half_sin / half_cos (R, H, T)
    of each step's displacement, moving (R, H, T): the step is at least MIN_STEP_M long (a shorter one holds
    the previous heading, start_sin / start_cos (R,) before the first longer one), confidence (R, H):
    float32 bits; the float64 arrays as their uint64 bits."""
    modes, steps = xy.shape[1], xy.shape[2]
    for r in range(len(at)):
        word = at[r]
        out[word] = np.uint32(modes)
        word += 1
        for h in range(modes):
            out[word] = np.uint32(steps)
            word += 1
            s, c = start_sin[r], start_cos[r]
            for t in range(steps):
                if moving[r, h, t]:
                    s, c = half_sin[r, h, t], half_cos[r, h, t]
                _put_u64(out, word, xy[r, h, t, 0])
                _put_u64(out, word + 2, xy[r, h, t, 1])
                _put_u64(out, word + 4, z[r])
                _put_u64(out, word + 6, np.uint64(0))
                _put_u64(out, word + 8, np.uint64(0))
                _put_u64(out, word + 10, s)
                _put_u64(out, word + 12, c)
                word += 14
            out[word], out[word + 1], out[word + 2] = np.uint32(0), np.uint32(time_step_ns), confidence[r, h]
            word += 3
