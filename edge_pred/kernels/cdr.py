"""The Autoware interface's loops (`edge_pred.runtime.autoware.messages`): the walk over a TrackedObjects
payload's objects (where each part starts, and their numbers), and PredictedObject records (the carried
parts around the CDR of the PredictedPath sequences, their headings computed per step) written straight
into the PredictedObjects payload.

Every value is copied as its bits (float64 as uint64, float32 as uint32), so the bytes are those numpy
writes for the same arrays."""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from edge_pred.kernels.compile import F1, F2, I1, compiled

F4 = "float64[:, :, :, ::1]"

WORDS = "uint32[::1]"


@intrinsic
def _bits_of(typingctx, value):
    """A float64 / float32 as the uint64 / uint32 of its bits (NaN payloads kept): what .view does."""
    bits_type = types.uint64 if value.bitwidth == 64 else types.uint32

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(bits_type))
    return bits_type(value), codegen


@intrinsic
def _put_f64(typingctx, out, word, value):
    """Writes the float64 value at the uint32 words out[word:word + 2] as one 8-byte store at their 4-aligned
    address (a little-endian host, as every uint32 word here assumes): two 4-byte stores cost the encoder a third
    more."""
    if value != types.float64 or out.dtype != types.uint32:
        return None

    def codegen(context, builder, signature, args):
        words = context.make_array(signature.args[0])(context, builder, args[0])
        at = builder.bitcast(builder.gep(words.data, [args[1]]), ir.DoubleType().as_pointer())
        builder.store(args[2], at, align=4)
        return context.get_dummy_value()
    return types.void(out, word, value), codegen


@intrinsic
def _copy_words(typingctx, out, word, source, at, count):
    """Copies source[at:at + count] to out[word:word + count] (uint32 words, not overlapping) as one memcpy:
    numba's loop for it is not vectorised (8 times slower)."""
    if out.dtype != types.uint32 or source.dtype != types.uint32:
        return None

    def codegen(context, builder, signature, args):
        into = context.make_array(signature.args[0])(context, builder, args[0])
        read = context.make_array(signature.args[2])(context, builder, args[2])
        cgutils.raw_memcpy(builder, builder.gep(into.data, [args[1]]), builder.gep(read.data, [args[3]]), args[4], 4)
        return context.get_dummy_value()
    return types.void(out, word, source, at, count), codegen


@njit
def _moves(dx, dy, squared, min_step):
    """hypot(dx, dy) >= min_step (squared: dx * dx + dy * dy), hypot only where squared is within 1e-4 of
    min_step ** 2 (NaN: False)."""
    limit = min_step * min_step
    if squared > limit * 1.0001:
        return True
    if squared < limit * 0.9999:
        return False
    return math.hypot(dx, dy) >= min_step


@njit(inline="always")
def _steps(xy, r, start_x, start_y, dx, dy):
    """Into dx, dy (H * T,: path after path) the displacement of each step of xy[r] (H, T, 2) from the previous
    point, the first from (start_x, start_y)."""
    i = 0
    for h in range(xy.shape[1]):
        px, py = start_x, start_y
        for t in range(xy.shape[2]):
            x, y = xy[r, h, t, 0], xy[r, h, t, 1]
            dx[i], dy[i] = x - px, y - py
            px, py = x, y
            i += 1


@njit(inline="always", error_model="numpy")
def _half_turns(dx, dy, sines, cosines):
    """Into sines, cosines the sin and cos of half the direction atan2(dy, dx) of each step, without a
    trigonometric call: the unit vector of the half angle, (cos, sin) along (r + dx, dy) (r the step's length)
    for dx >= 0, along (|dy|, r - dx) with the sign of dy otherwise, neither a difference of near values (the
    cosine at +-pi too), so both within 2 ulp of the exact values and within 2.3e-16 of libm's sin / cos of half
    libm's atan2 (tests/runtime/test_autoware_messages.py) where dx * dx + dy * dy is within [1e-290, 1e300].
    Returns how many steps' squares are not (over- or underflowing, infinite, zero; NaN not counted): the
    caller takes those by `_out_of_range_by_atan2`. A loop LLVM vectorises (4 steps an instruction;
    error_model="numpy": no branch for a zero division)."""
    beyond = 0
    for i in range(len(dx)):
        squared = dx[i] * dx[i] + dy[i] * dy[i]
        r = math.sqrt(squared)
        east = dx[i] >= 0.0
        c = r + dx[i] if east else abs(dy[i])
        s = dy[i] if east else math.copysign(r - dx[i], dy[i])
        norm = math.sqrt(c * c + s * s)
        sines[i], cosines[i] = s / norm, c / norm
        beyond += (squared < 1e-290) | (squared > 1e300)
    return beyond


@njit(inline="always")
def _out_of_range_by_atan2(dx, dy, sines, cosines):
    """Into sines, cosines sin and cos of half the atan2 of the steps whose squares are out of `_half_turns`'
    range."""
    for i in range(len(dx)):
        if not 1e-290 <= dx[i] * dx[i] + dy[i] * dy[i] <= 1e300:
            sines[i], cosines[i] = _half_atan2(dx[i], dy[i])


@njit(inline="always")
def _half_atan2(dx, dy):
    """sin and cos of half atan2(dy, dx)."""
    half = 0.5 * math.atan2(dy, dx)
    return math.sin(half), math.cos(half)


@compiled(f"int64({I1}, {I1}, {I1}, int64[:, ::1], int64, {I1}, int64[:, ::1], {I1}, {I1})")
def record_layout(rows, batch_ends, batch_paths_bytes, carried_parts, header_bytes, slots, parts, at, placed_rows):
    """The PredictedObjects payload's layout for n objects (rows (n,): their frame rows, batch after batch;
    batch_ends: where each batch's rows end, batch_paths_bytes: the bytes of each of its objects' paths
    sequence): into slots (n,), each object's place (its rank by frame row); by place, into parts (n, 4) the
    carried_parts row of its frame row (where its head and tail start in the carried words, their numbers of
    words), into at (n,) the uint32 word where its record starts (after header_bytes: the first record at
    4 mod 8 takes one more word, before its kinematics) and into placed_rows (n,) its frame row. Returns the
    payload's bytes (a multiple of 4: the last tail ends 8-aligned)."""
    order = np.argsort(rows)
    end = header_bytes
    for place in range(len(rows)):
        i = order[place]
        batch = 0
        while batch_ends[batch] <= i:
            batch += 1
        row = rows[i]
        slots[i], placed_rows[place] = place, row
        for k in range(4):
            parts[place, k] = carried_parts[row, k]
        at[place] = end // 4
        end += 4 * (carried_parts[row, 1] + carried_parts[row, 3]) + batch_paths_bytes[batch]
        if place == 0 and (header_bytes - 4) % 8:
            end += 4
    return end


@compiled(f"void({WORDS}, Array(uint32, 1, 'C', readonly=True), {I1}, {I1}, int64[:, ::1], int64, "
          f"{F4}, {F2}, {F2}, {I1}, {F1}, float64, int64)", error_model="numpy")  # _half_turns vectorised
def write_predicted_objects(out, carried, slots, at, parts, kinematics_words, xy, prob, start, placed_rows, z,
                            min_step, time_step_ns):
    """Writes a batch's PredictedObject records into out (a payload's uint32 words, CDR counting from the
    header's end at word 1): row r of the batch is the object at place slots[r] of the payload, whose record
    starts at word at[place] (record_layout): its head (carried[parts[place, 0]:][:parts[place, 1]], laid out
    for an 8-aligned start: a record at 4 mod 8 gets one zero word before its last kinematics_words), its
    `predicted_paths` sequence, its tail (carried[parts[place, 2]:][:parts[place, 3]]).
    The sequence: its length H, then per path its length T, T poses (x, y, z[row], orientation (0, 0,
    sin, cos) of the half heading, `_half_turns`), time_step (0 s, time_step_ns) and confidence (prob (R, H) as float32),
    without padding, row = placed_rows[place] its frame row. xy (R, H, T, 2); a step's heading: its
    displacement's (from the previous point, the first from start[row, :2]) when it is at least min_step
    long, else the previous heading (start[row, 2] before the first such step)."""
    modes, steps = xy.shape[1], xy.shape[2]
    n = modes * steps  # an object's steps, in scratch arrays (small: a batch's would be mmapped afresh per call)
    dx, dy, sines, cosines = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for r in range(len(slots)):
        slot = slots[r]
        word, head, count = at[slot], parts[slot, 0], parts[slot, 1]
        if (word - 1) % 2:  # the kinematics (8-aligned) need one more word
            _copy_words(out, word, carried, head, count - kinematics_words)
            out[word + count - kinematics_words] = np.uint32(0)
            _copy_words(out, word + count - kinematics_words + 1, carried, head + count - kinematics_words,
                        kinematics_words)
            word += count + 1
        else:
            _copy_words(out, word, carried, head, count)
            word += count
        row = placed_rows[slot]
        _steps(xy, r, start[row, 0], start[row, 1], dx, dy)
        if _half_turns(dx, dy, sines, cosines):
            _out_of_range_by_atan2(dx, dy, sines, cosines)
        i = 0
        half = 0.5 * start[row, 2]
        start_sin, start_cos = math.sin(half), math.cos(half)
        out[word] = np.uint32(modes)
        word += 1
        for h in range(modes):
            out[word] = np.uint32(steps)
            word += 1
            s, c = start_sin, start_cos
            for t in range(steps):
                squared = dx[i] * dx[i] + dy[i] * dy[i]
                if _moves(dx[i], dy[i], squared, min_step):
                    s, c = sines[i], cosines[i]
                _put_f64(out, word, xy[r, h, t, 0])
                _put_f64(out, word + 2, xy[r, h, t, 1])
                _put_f64(out, word + 4, z[row])
                _put_f64(out, word + 6, 0.0)
                _put_f64(out, word + 8, 0.0)
                _put_f64(out, word + 10, s)
                _put_f64(out, word + 12, c)
                word += 14
                i += 1
            out[word], out[word + 1], out[word + 2] = np.uint32(0), np.uint32(time_step_ns), _bits_of(np.float32(prob[r, h]))
            word += 3
        _copy_words(out, word, carried, parts[slot, 2], parts[slot, 3])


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


@compiled(f"boolean({F2}, int64[:, ::1], {F2}, boolean[::1], float64, float64, float64)")
def map_frame_kinematics(numbers, layout, kinematics, usable, max_abs_coordinate, max_abs_speed, max_size):
    """Of each object scanned (numbers (N, 11): scan_tracked_objects' pose, twist and dimensions; layout:
    its rows), into kinematics (N, 5): x, y, the yaw of the quaternion, atan2(2(wz + xy), w^2 + x^2 - y^2 -
    z^2), and the twist rotated by the yaw into the map frame (NaN both where either is NaN: unknown); into
    usable (N,): whether |x|, |y| <= max_abs_coordinate, the quaternion is finite and not zero (its squared
    norm at least 1e-12), and the velocity unknown or at most max_abs_speed. Returns whether every object
    is usable and a bounding box (shape type 0) of dimensions x, y within (0, max_size]."""
    plain = True
    for i in range(numbers.shape[0]):
        x, y = numbers[i, 0], numbers[i, 1]
        qx, qy, qz, qw = numbers[i, 3], numbers[i, 4], numbers[i, 5], numbers[i, 6]
        tx, ty = numbers[i, 7], numbers[i, 8]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = c * tx - s * ty, s * tx + c * ty
        unknown = math.isnan(tx) or math.isnan(ty)
        usable[i] = (abs(x) <= max_abs_coordinate and abs(y) <= max_abs_coordinate and math.isfinite(qx)
                     and math.isfinite(qy) and math.isfinite(qz) and math.isfinite(qw)
                     and qx * qx + qy * qy + qz * qz + qw * qw >= 1e-12
                     and (unknown or math.hypot(vx, vy) <= max_abs_speed))
        if unknown:
            vx, vy = np.nan, np.nan
        kinematics[i, 0], kinematics[i, 1], kinematics[i, 2], kinematics[i, 3], kinematics[i, 4] = x, y, yaw, vx, vy
        plain = (plain and usable[i] and layout[i, 7] == 0 and 0.0 < numbers[i, 9] <= max_size
                 and 0.0 < numbers[i, 10] <= max_size)
    return plain


@compiled(types.int64(types.Array(types.uint32, 1, "C", readonly=True), types.int64[:, ::1], types.int64,
                      types.uint32[::1], types.int64[:, ::1]))
def carried_words(payload, layout, kinematics_bytes, words, parts):
    """Writes what each scanned object (layout: scan_tracked_objects' rows) carries into its PredictedObject
    as words of its payload (the payload's whole uint32 words) into words (room for len(payload) + 2 words
    per object): per object its head (the UUID, existence probability and classification, then the
    kinematics, laid out for an object that starts 8-aligned), then its tail (the shape type and 3 pad
    bytes, the footprint's length and points, a pad word where the points end 4 mod 8, the dimensions),
    laid out to follow the predicted paths (which end 4 mod 8); into parts (N, 4) where each object's head
    and tail start in words and their numbers of words. Returns the words written."""
    n = layout.shape[0]
    word = 0
    for i in range(n):
        start, end_class, kinematics = layout[i, 0] // 4, layout[i, 1] // 4, layout[i, 2] // 4
        points, end_points, dims = layout[i, 3] // 4, layout[i, 4] // 4, layout[i, 5] // 4
        parts[i, 0] = word
        _copy_words(words, word, payload, start, end_class - start)
        _copy_words(words, word + end_class - start, payload, kinematics, kinematics_bytes // 4)
        word += end_class - start + kinematics_bytes // 4
        parts[i, 1], parts[i, 2] = word - parts[i, 0], word
        words[word] = np.uint32(layout[i, 7])
        _copy_words(words, word + 1, payload, points - 1, end_points - points + 1)
        word += end_points - points + 2
        if layout[i, 8] % 2 == 0:
            words[word] = np.uint32(0)
            word += 1
        _copy_words(words, word, payload, dims, 6)
        word += 6
        parts[i, 3] = word - parts[i, 2]
    return word
