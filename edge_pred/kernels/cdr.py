"""The Autoware interface's loops (`edge_pred.runtime.autoware.messages`): the walk over a TrackedObjects
payload's objects (where each part starts, and their numbers), and predicted paths laid out as the CDR of
PredictedPath sequences, straight into the PredictedObjects payload.

Every value is copied as its bits (float64 as uint64, float32 as uint32), so the bytes are those numpy
writes for the same arrays."""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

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


SCANNED, CLASSIFICATION_OVERFLOW, POINTS_OVERFLOW, TRUNCATED, PAST_END = 0, 1, 2, 3, 4  # scan_tracked_objects' status


@njit(inline="always")
def _u32(buf, at):
    return np.int64(buf[at]) | np.int64(buf[at + 1]) << 8 | np.int64(buf[at + 2]) << 16 | np.int64(buf[at + 3]) << 24


@intrinsic
def _as_float(typingctx, bits):
    """bits (uint64, uint32) as the float of their width (float64, float32), every bit kept (NaN payloads
    too): what .view does, without numba compiling a slice and .view's checks per call."""
    float_type = types.float64 if bits.bitwidth == 64 else types.float32

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(float_type))
    return float_type(bits), codegen


@njit  # not inlined in numba's IR: typed once, not at each use (LLVM inlines the call)
def _f32(buf, at):
    """The little-endian float32 at buf[at:at + 4]."""
    return _as_float(np.uint32(_u32(buf, at)))


@njit
def _f64(buf, at):
    """The little-endian float64 at buf[at:at + 8]."""
    return _as_float(np.uint64(_u32(buf, at)) | np.uint64(_u32(buf, at + 4)) << np.uint64(32))


@compiled(types.Tuple((types.int64[:, ::1], types.float64[:, ::1], types.int64, types.int64))(
    types.Array(types.uint8, 1, "C", readonly=True), types.int64, types.int64, types.int64, types.int64))
def scan_tracked_objects(buf, pos, n, kinematics_bytes, twist_offset):
    """The n TrackedObjects from buf[pos] (a payload's bytes): where their parts start, one row per object
    (start, end of the classification, kinematics, footprint points, their end, dimensions, label of the most
    probable classification (the first on a tie, 0 for none), shape type, number of points); their numbers
    (N, 11): the pose's 7, the twist's linear x, y (at twist_offset in the kinematics), the dimensions' x, y;
    a status (SCANNED, else what stopped the scan) and its value (the count that does not fit, or the end
    PAST_END found)."""
    size = len(buf)
    layout = np.zeros((n, 9), dtype=np.int64)
    numbers = np.zeros((n, 11))
    for i in range(n):
        if pos + 24 > size:
            return layout, numbers, TRUNCATED, 0
        n_class = _u32(buf, pos + 20)
        if 8 * n_class > size - pos:
            return layout, numbers, CLASSIFICATION_OVERFLOW, n_class
        end_class = pos + 24 + 8 * n_class
        label, best = 0, -np.inf
        for c in range(n_class):
            at = pos + 24 + 8 * c
            if at + (1 if n_class == 1 else 8) > size:
                return layout, numbers, TRUNCATED, 0
            prob = _f32(buf, at + 4) if n_class > 1 else np.float32(0.0)
            if n_class == 1 or prob > best:
                label, best = buf[at], prob
        k = end_class + (4 - end_class) % 8
        if k + kinematics_bytes + 8 > size:
            return layout, numbers, TRUNCATED, 0
        n_points = _u32(buf, k + kinematics_bytes + 4)
        if 12 * n_points > size - pos:
            return layout, numbers, POINTS_OVERFLOW, n_points
        points_at = k + kinematics_bytes + 8
        end_points = points_at + 12 * n_points
        dims_at = end_points + 4 * (n_points % 2)
        row = layout[i]
        row[0], row[1], row[2], row[3], row[4], row[5] = pos, end_class, k, points_at, end_points, dims_at
        row[6], row[7], row[8] = label, buf[k + kinematics_bytes + 2], n_points
        for j in range(7):
            numbers[i, j] = _f64(buf, k + 8 * j)
        numbers[i, 7], numbers[i, 8] = _f64(buf, k + twist_offset), _f64(buf, k + twist_offset + 8)
        pos = dims_at + 24
        if pos <= size:  # else the payload is refused
            numbers[i, 9], numbers[i, 10] = _f64(buf, dims_at), _f64(buf, dims_at + 8)
    if pos > size:
        return layout, numbers, PAST_END, pos
    return layout, numbers, SCANNED, pos
