"""The output stage's loops (`edge_pred.runtime`): predicted paths and Gaussians to the map frame, rounded,
and their JSON text as orjson writes it."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from edge_pred.kernels.compile import F1, F2, F3, I1, compiled


@njit(inline="always")
def _not_negative(value: float) -> float:
    """np.maximum(value, 0.0): value where value >= 0 (-0.0 included) or value is NaN, else 0.0."""
    return value if value >= 0.0 or value != value else 0.0


@compiled(f"Tuple((float64[:, :, :, ::1], float64[:, :, :, ::1]))(float32[:, :, :, ::1], float32[:, :, :, ::1], {I1}, "
           f"{F2}, {F1}, {F1}, float64)")
def map_frame_paths(xy, sigma, rows, origin, cos, sin, scale):
    """Agent-frame paths xy (A, H, T, 2) and Gaussians sigma (A, H, T, 3: sigma_x, sigma_y, rho) of the given
    rows, in the map frame of each row's origin (R, 2) and heading (cos, sin), rounded as np.round to
    1 / scale: (R, H, T, 2) and (R, H, T, 3) float64."""
    modes, steps = xy.shape[1], xy.shape[2]
    out_xy, out_sigma = np.empty((len(rows), modes, steps, 2)), np.empty((len(rows), modes, steps, 3))
    for i in range(len(rows)):
        a = rows[i]
        c, s = cos[i], sin[i]
        cc, ss, cs2, cs, c2s2 = c * c, s * s, 2 * c * s, c * s, c * c - s * s
        for h in range(modes):
            for t in range(steps):
                x, y = np.float64(xy[a, h, t, 0]), np.float64(xy[a, h, t, 1])
                out_xy[i, h, t, 0] = np.rint(((c * x - s * y) + origin[i, 0]) * scale) / scale
                out_xy[i, h, t, 1] = np.rint(((s * x + c * y) + origin[i, 1]) * scale) / scale
                sx, sy, rho = np.float64(sigma[a, h, t, 0]), np.float64(sigma[a, h, t, 1]), np.float64(sigma[a, h, t, 2])
                cxx, cyy, cxy = sx * sx, sy * sy, rho * sx * sy
                mxx = cc * cxx - cs2 * cxy + ss * cyy
                myy = ss * cxx + cs2 * cxy + cc * cyy
                mxy = cs * (cxx - cyy) + c2s2 * cxy
                msx, msy = math.sqrt(_not_negative(mxx)), math.sqrt(_not_negative(myy))
                spread = msx * msy
                mrho = mxy / spread if spread > 1e-12 else 0.0
                mrho = 1.0 if mrho > 1.0 else (-1.0 if mrho < -1.0 else mrho)  # np.clip, NaN kept
                out_sigma[i, h, t, 0] = np.rint(msx * scale) / scale
                out_sigma[i, h, t, 1] = np.rint(msy * scale) / scale
                out_sigma[i, h, t, 2] = np.rint(mrho * scale) / scale
    return out_xy, out_sigma


MAX_DECIMAL_UNITS = 1e15  # |value| * 10**decimals under this: at most 15 significant digits, printed exactly
MAX_FIXED_DECIMALS = 5  # orjson writes magnitudes under 1e-5 with an exponent (1e-6), this writes none


@njit(inline="always", error_model="numpy")
def _write_decimal(out, n, value, scale, decimals):
    """Writes value at out[n:] as orjson prints it, its shortest form ("-0.0", "12.0", "12.345", "0.05"),
    where value is the float64 nearest to a whole number of 1 / scale = 10**-decimals, fewer than
    MAX_DECIMAL_UNITS of them: returns the end; else -1 (NaN, +-inf, a finer or a huge value)."""
    magnitude = abs(value)
    units = np.rint(magnitude * scale)
    if not (units < MAX_DECIMAL_UNITS and units / scale == magnitude):
        return -1
    if math.copysign(1.0, value) < 0.0:
        out[n] = 45  # "-"
        n += 1
    whole = np.int64(math.floor(magnitude))  # exact: magnitude is within 1e-4 units of its decimal
    fraction = np.int64(units) - whole * np.int64(scale)
    width, rest = 1, whole // 10
    while rest > 0:
        width += 1
        rest //= 10
    for i in range(n + width - 1, n - 1, -1):
        out[i] = 48 + whole % 10
        whole //= 10
    n += width
    out[n] = 46  # "."
    n += 1
    places = max(decimals, 1)
    while places > 1 and fraction % 10 == 0:  # the fraction's trailing zeros, one digit kept
        fraction //= 10
        places -= 1
    for i in range(n + places - 1, n - 1, -1):
        out[i] = 48 + fraction % 10
        fraction //= 10
    return n + places


@compiled(f"Tuple((uint8[::1], {I1}))({F3}, int64)", error_model="numpy")
def decimal_json_lists(values, decimals):
    """Per m, values[m] (M, R, C) as the JSON text orjson writes for it, [[v, ...], ...], where each value is
    a whole number of 10**-decimals (_write_decimal; decimals 0 to MAX_FIXED_DECIMALS): the texts,
    concatenated, and where each ends (M,). The text of an m with any other value, or of every m for other
    decimals, is empty, for orjson to write that array instead."""
    count, rows, cols = values.shape
    if not 0 <= decimals <= MAX_FIXED_DECIMALS:
        return np.empty(0, dtype=np.uint8), np.zeros(count, dtype=np.int64)
    scale = 10.0**decimals
    value_width = 19  # sign, 15 digits, point, one more digit (decimals 0: "12.0"), comma
    out = np.empty(count * (rows * (cols * value_width + 2) + 2), dtype=np.uint8)
    ends = np.empty(count, dtype=np.int64)
    n = 0
    for m in range(count):
        start = n
        out[n] = 91  # "["
        n += 1
        for r in range(rows):
            out[n] = 91
            n += 1
            for c in range(cols):
                n = _write_decimal(out, n, values[m, r, c], scale, decimals)
                if n < 0:
                    break
                out[n] = 44  # ","
                n += 1
            if n < 0:
                break
            out[n - 1] = 93  # "]" over the last comma
            out[n] = 44
            n += 1
        if n < 0:
            n = start
        else:
            out[n - 1] = 93
        ends[m] = n
    return out[:n], ends


def _literal(text: bytes) -> np.ndarray:
    """A byte string as a read-only uint8 array (numba freezes it into the kernel as a constant)."""
    array = np.frombuffer(text, dtype=np.uint8).copy()
    array.setflags(write=False)
    return array


_ID, _FALLBACK, _TRUE, _FALSE, _MODES, _PROB, _LANE, _XY, _SIGMA = (_literal(t) for t in (
    b'{"id":', b',"fallback":', b"true", b"false", b',"modes":[', b'{"prob":', b',"lane_id":', b',"xy":', b',"sigma":'))


@njit(inline="always")
def _put(out, n, source, start, stop):
    """Copies source[start:stop] to out[n:]; returns the end."""
    out[n:n + stop - start] = source[start:stop]
    return n + stop - start


@njit(error_model="numpy")
def _write_probability(out, n, value, scale, decimals):
    """A probability rounded to `decimals` as orjson prints it: _write_decimal, but 1 to 9 units of
    10**-decimals where decimals > MAX_FIXED_DECIMALS with orjson's exponent ("5e-6"). The end, or -1."""
    units = np.rint(abs(value) * scale)
    if decimals > MAX_FIXED_DECIMALS and 0.0 < units < 10.0 ** (decimals - MAX_FIXED_DECIMALS):
        if 1.0 <= units <= 9.0 and value > 0.0 and units / scale == value and decimals <= 9:
            out[n] = 48 + np.int64(units)
            out[n + 1], out[n + 2], out[n + 3] = 101, 45, 48 + decimals  # "e-" and one exponent digit
            return n + 4
        return -1  # an exponent form of more digits: left to orjson
    return _write_decimal(out, n, value, scale, decimals)


@compiled(f"Tuple((uint8[::1], {I1}))(uint8[::1], {I1}, boolean, {F2}, int64, uint8[::1], {I1}, uint8[::1], {I1}, uint8[::1], {I1})",
          error_model="numpy")
def objects_json(id_text, id_ends, fallback, prob, prob_decimals, lane_text, lane_ends, xy_text, xy_ends, sigma_text, sigma_ends):
    """Per object r of a batch (R objects, H modes), the JSON text orjson writes for
    {"id": ID, "fallback": F, "modes": [{"prob": P, "lane_id": L, "xy": XY, "sigma": SIGMA}, ...]}, from
    the texts of its parts, each concatenated with where each ends: ID of object r (id_ends (R,)), L, XY and
    SIGMA of mode (r, h) (lane_ends, xy_ends, sigma_ends (R * H,); XY and SIGMA as decimal_json_lists writes
    them), P prob (R, H) rounded to prob_decimals. The texts, concatenated, and where each ends (R,); the
    text of an object with an empty XY or SIGMA (a value decimal_json_lists leaves to orjson) or a
    probability written with a longer exponent is empty, for orjson to write that object instead."""
    count, modes = prob.shape
    prob_scale = 10.0**prob_decimals
    fixed = len(_ID) + len(_FALLBACK) + len(_FALSE) + len(_MODES) + 2
    per_mode = len(_PROB) + 24 + len(_LANE) + len(_XY) + len(_SIGMA) + 2
    out = np.empty(len(id_text) + len(lane_text) + len(xy_text) + len(sigma_text) + count * (fixed + modes * per_mode),
                   dtype=np.uint8)
    ends = np.empty(count, dtype=np.int64)
    n = 0
    for r in range(count):
        start = n
        n = _put(out, n, _ID, 0, len(_ID))
        n = _put(out, n, id_text, id_ends[r - 1] if r else 0, id_ends[r])
        n = _put(out, n, _FALLBACK, 0, len(_FALLBACK))
        n = _put(out, n, _TRUE, 0, len(_TRUE)) if fallback else _put(out, n, _FALSE, 0, len(_FALSE))
        n = _put(out, n, _MODES, 0, len(_MODES))
        for h in range(modes):
            k = r * modes + h
            xy_start, sigma_start = xy_ends[k - 1] if k else 0, sigma_ends[k - 1] if k else 0
            if xy_ends[k] == xy_start or sigma_ends[k] == sigma_start:
                n = -1
                break
            n = _put(out, n, _PROB, 0, len(_PROB))
            n = _write_probability(out, n, prob[r, h], prob_scale, prob_decimals)
            if n < 0:
                break
            n = _put(out, n, _LANE, 0, len(_LANE))
            n = _put(out, n, lane_text, lane_ends[k - 1] if k else 0, lane_ends[k])
            n = _put(out, n, _XY, 0, len(_XY))
            n = _put(out, n, xy_text, xy_start, xy_ends[k])
            n = _put(out, n, _SIGMA, 0, len(_SIGMA))
            n = _put(out, n, sigma_text, sigma_start, sigma_ends[k])
            out[n], out[n + 1] = 125, 44  # "},"
            n += 2
        if n < 0:
            n = start
        else:
            if modes:
                n -= 1  # the last comma
            out[n], out[n + 1] = 93, 125  # "]}"
            n += 2
        ends[r] = n
    return out[:n], ends
