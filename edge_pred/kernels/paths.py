"""The output stage's JSON loops (`edge_pred.runtime`): the predicted objects' JSON text as orjson writes it (their
paths mapped to the map frame first: `kernels.map_frame`)."""

from __future__ import annotations

import math
import sys

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from edge_pred.kernels.compile import F2, I1, compiled

F4 = "float64[:, :, :, ::1]"


MAX_DECIMAL_UNITS = 1e15  # |value| * 10**decimals under this: at most 15 significant digits, printed exactly
MAX_FIXED_DECIMALS = 5  # orjson writes magnitudes under 1e-5 with an exponent (1e-6), this writes none
_DIGITS = np.array([[48 + i // 100, 48 + i // 10 % 10, 48 + i % 10] for i in range(1000)], dtype=np.uint8)  # "000".."999"
_SIGNIFICANT = np.array([3 - (i % 10 == 0) - (i % 100 == 0) for i in range(1000)], dtype=np.int64)  # "120": 2
_LEADING = np.array([list(b"%-3d" % i) for i in range(1000)], dtype=np.uint8)  # "7  ".."999": no leading zeros
_WIDTH = np.array([len(str(i)) for i in range(1000)], dtype=np.int64)  # "7": 1
_POWERS = np.array([10**k for k in range(19)], dtype=np.int64)
_DIGITS.setflags(write=False)
_SIGNIFICANT.setflags(write=False)
_LEADING.setflags(write=False)
_WIDTH.setflags(write=False)
_POWERS.setflags(write=False)


@njit(inline="always")
def _decimal_format(decimals):
    """What _write_decimal needs for `decimals`: 10**decimals (float and uint64), then the fraction's groups of
    3 digits and the factor that pads it to them (decimals 3: 1 group, factor 1; decimals 5: 2 groups, 10)."""
    groups = max((decimals + 2) // 3, 1)
    return 10.0**decimals, np.uint64(_POWERS[decimals]), groups, np.uint64(_POWERS[3 * groups - decimals])


@njit(inline="always")
def _put_group(out, i, group):
    """Writes the 3 digits of group (0 to 999, leading zeros included) at out[i:] (i uint64: + 1 would make
    it signed, an index numba checks for wrapping around)."""
    out[i], out[i + np.uint64(1)], out[i + np.uint64(2)] = _DIGITS[group, 0], _DIGITS[group, 1], _DIGITS[group, 2]


@njit(inline="always")
def _put_sign(out, n, value):
    """Writes "-" at out[n] (n uint64) whatever value's sign; the end: past it where value's sign bit is set
    (-0.0 included), else n (no branch: the sign of a rho changes from value to value)."""
    out[n] = 45
    return n + np.uint64(math.copysign(1.0, value) < 0.0)


@njit(inline="always")
def _put_short_whole(out, n, whole):
    """Writes the 1 to 3 digits of whole (uint64 under 1000) at out[n:] (n uint64), and up to 2 bytes past
    them; returns the end (no branch on the width)."""
    out[n], out[n + np.uint64(1)], out[n + np.uint64(2)] = _LEADING[whole, 0], _LEADING[whole, 1], _LEADING[whole, 2]
    return n + np.uint64(_WIDTH[whole])


@njit(inline="always")
def _write_whole(out, n, whole):
    """Writes the digits of whole (uint64) at out[n:] (n uint64), 3 at a time from the last; returns the end."""
    width = np.uint64(1)
    while width < np.uint64(19) and whole >= np.uint64(_POWERS[width]):
        width += np.uint64(1)
    i = n + width
    while whole >= np.uint64(1000):
        rest = whole // np.uint64(1000)
        i -= np.uint64(3)
        _put_group(out, i, whole - rest * np.uint64(1000))
        whole = rest
    if whole >= np.uint64(100):  # the leading 1 to 3 digits
        _put_group(out, n, whole)
    elif whole >= np.uint64(10):
        out[n], out[n + np.uint64(1)] = _DIGITS[whole, 1], _DIGITS[whole, 2]
    else:
        out[n] = _DIGITS[whole, 2]
    return n + width


@njit(inline="always")
def _put_short_fraction(out, n, fraction):
    """Writes fraction (uint64 under 1000: 3 digits, leading zeros included) at out[n:] (n uint64) without its
    trailing zeros, one digit kept; returns the end. Writes up to 2 bytes past it."""
    _put_group(out, n, fraction)
    return n + np.uint64(_SIGNIFICANT[fraction])


@njit(inline="always")
def _write_long_fraction(out, n, fraction, groups):
    """_put_short_fraction for a fraction of groups (2 or more) * 3 digits."""
    thousand = np.uint64(1000)
    while groups > 1 and fraction % thousand == np.uint64(0):
        fraction //= thousand
        groups -= 1
    rest = fraction // thousand
    group = fraction - rest * thousand
    i = n + np.uint64(3 * (groups - 1))
    end = _put_short_fraction(out, i, group)
    for _ in range(groups - 1):
        fraction = rest
        rest = fraction // thousand
        i -= np.uint64(3)
        _put_group(out, i, fraction - rest * thousand)
    return end


@njit(inline="always", error_model="numpy")
def _decimal_units(value, scale):
    """|value| as a whole number of 1 / scale (a float), where value is the float64 nearest to such a number,
    fewer than MAX_DECIMAL_UNITS of them; else -1.0 (NaN, +-inf, a finer or a huge value)."""
    magnitude = abs(value)
    units = np.rint(magnitude * scale)
    return units if units < MAX_DECIMAL_UNITS and units / scale == magnitude else -1.0


@njit(inline="always", error_model="numpy")
def _write_decimal(out, n, value, units, units_per_one, groups, pad):
    """Writes value at out[n:] (n uint64) as orjson prints it, its shortest form ("-0.0", "12.0", "12.345",
    "0.05"), units its _decimal_units (not -1.0), units_per_one, groups, pad: _decimal_format(decimals);
    returns the end. Writes up to 2 bytes past it.

    Checking value is the caller's (_decimal_units): with a return of -1 in here, or a call, numba keeps the
    reference counting of `out` that it adds around an inlined function, an atomic increment and decrement
    per value that took 40% of objects_json's time."""
    n = _put_sign(out, n, value)
    whole = np.uint64(np.int64(math.floor(abs(value))))  # exact: |value| is within 1e-4 units of its decimal
    if whole < np.uint64(1000):  # a path's metres, a sigma
        n = _put_short_whole(out, n, whole)
    else:
        n = _write_whole(out, n, whole)
    return _write_fraction(out, n, units, whole, units_per_one, groups, pad)


@njit(inline="always")
def _write_fraction(out, n, units, whole, units_per_one, groups, pad):
    """Writes the point and the fraction of a value of `units` (a float, a whole number of 10**-decimals) and
    whole part `whole` (uint64) at out[n:] (n uint64), as _write_decimal; returns the end."""
    out[n] = 46  # "."
    fraction = (np.uint64(np.int64(units)) - whole * units_per_one) * pad
    if groups == 1:  # decimals 0 to 3
        return _put_short_fraction(out, n + np.uint64(1), fraction)
    return _write_long_fraction(out, n + np.uint64(1), fraction, groups)


def _literal(text: bytes) -> np.ndarray:
    """A byte string as a read-only uint8 array (numba freezes it into the kernel as a constant)."""
    array = np.frombuffer(text, dtype=np.uint8).copy()
    array.setflags(write=False)
    return array


_ID, _FALLBACK, _TRUE, _FALSE, _MODES, _PROB, _LANE, _NULL, _XY, _SIGMA = (_literal(t) for t in (
    b'{"id":', b',"fallback":', b"true", b"false", b',"modes":[', b'{"prob":', b',"lane_id":', b"null", b',"xy":', b',"sigma":'))
VALUE_WIDTH = 19  # the most a value's text takes, comma included: sign, 15 digits, point, one more digit ("12.0")
PROB_WIDTH = 24  # the most a probability's text takes


@njit(inline="always")
def _put(out, n, source, start, stop):
    """Copies source[start:stop] to out[n:]; returns the end."""
    for i in range(stop - start):  # a loop: a slice assignment checks for overlap and may allocate a copy
        out[n + i] = source[start + i]
    return n + stop - start


@njit(error_model="numpy")
def _write_probability(out, n, value, decimals, scale, units_per_one, groups, pad):
    """A probability rounded to `decimals` as orjson prints it: _write_decimal, but 1 to 9 units of
    10**-decimals where decimals > MAX_FIXED_DECIMALS with orjson's exponent ("5e-6"). The end, or -1, for any
    value but 0.0 to 1.0 too (-0.0 included): the whole part is one digit, no sign (no second copy of
    _write_decimal for numba to compile)."""
    units = np.rint(abs(value) * scale)
    if decimals > MAX_FIXED_DECIMALS and 0.0 < units < 10.0 ** (decimals - MAX_FIXED_DECIMALS):
        if 1.0 <= units <= 9.0 and value > 0.0 and units / scale == value and decimals <= 9:
            out[n] = 48 + np.int64(units)
            out[n + 1], out[n + 2], out[n + 3] = 101, 45, 48 + decimals  # "e-" and one exponent digit
            return n + 4
        return -1  # an exponent form of more digits: left to orjson
    if not 0.0 <= value <= 1.0 or math.copysign(1.0, value) < 0.0:
        return -1
    units = _decimal_units(value, scale)
    if units < 0.0:
        return -1
    whole = np.uint64(value == 1.0)
    out[n] = np.uint64(48) + whole
    return np.int64(_write_fraction(out, np.uint64(n + 1), units, whole, units_per_one, groups, pad))


@intrinsic
def _store_word(typingctx, out, n, word):
    """Stores word (uint64) at out[n:n + 8] (n uint64) in one unaligned store, its bytes in memory order."""
    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        target = builder.bitcast(builder.gep(data, [args[1]]), ir.IntType(64).as_pointer())
        builder.store(args[2], target, align=1)
        return context.get_dummy_value()
    return types.void(out, n, word), codegen


def _texts_table(texts: list[bytes]) -> np.ndarray:
    """Texts of at most 7 bytes as read-only uint64 entries that hold, in memory order, the text (zero-padded)
    then its length in the last byte (a little-endian host's high byte)."""
    assert sys.byteorder == "little"
    packed = b"".join(text.ljust(7, b"\0") + bytes([len(text)]) for text in texts)
    entries = np.frombuffer(packed, dtype=np.uint64).copy()
    entries.setflags(write=False)
    return entries


WORD_WHOLES = 1000  # the whole parts the tables hold: 0 to 999
_SIGNED_WHOLE_TEXTS = _texts_table([sign + b"%d." % i for i in range(WORD_WHOLES) for sign in (b"", b"-")])  # "-7."
_FRACTION_TEXTS = _texts_table([(b"%03d" % i).rstrip(b"0").ljust(1, b"0") + b"," for i in range(1000)])  # 120 -> "12,"
CODE_APART = np.int32(2 * WORD_WHOLES << 10)  # the code of a value _write_decimal writes (its whole part not in the table)


@njit(inline="always", error_model="numpy")
def _value_codes(values, row, codes, scale, units_per_one, pad, word_wholes):
    """Per value i of values[row], into codes[i] (int32): (2 whole + sign) << 10 | fraction (its whole part and
    whether it prints a "-", the fraction as _put_short_fraction takes it) where the whole part is under
    word_wholes, else CODE_APART (written from the value itself). Returns whether every value is one
    _decimal_units accepts. A loop without a branch, which the compiler vectorises (the division too)."""
    decimals = True
    for i in range(values.shape[1]):
        value = values[row, i]
        magnitude = abs(value)
        units = np.rint(magnitude * scale)
        decimal = (units < MAX_DECIMAL_UNITS) & (units / scale == magnitude)
        decimals &= decimal
        whole = np.floor(magnitude)  # a float: math.floor's int64 would go through a scalar conversion
        sign = 512.0 - math.copysign(512.0, value)  # 1024.0 where the sign bit is set, else 0.0
        code = whole * 2048.0 + sign + (units - whole * units_per_one) * pad
        codes[i] = np.int32(code) if decimal & (whole < word_wholes) else CODE_APART
    return decimals


@njit(inline="always", error_model="numpy")
def _write_lists(out, n, codes, values, row, first, count, width, scale, units_per_one, groups, pad):
    """Writes the count values of values[row, first:] (their codes codes[first:], _value_codes), count / width
    points of width values, as orjson writes them, [[v, ...], ...] (the text of _write_decimal); returns the end
    (n and the end uint64). A coded value is two 8-byte stores: the text of its sign, whole part and point, then
    that of its fraction and comma, each from its table (up to 6 bytes past the end, which the next store
    covers); a value coded CODE_APART is _write_decimal's text and a comma."""
    out[n] = 91  # "["
    n += np.uint64(1)
    for t in range(first, first + count, width):
        out[n] = 91
        n += np.uint64(1)
        for c in range(np.uint64(t), np.uint64(t + width)):
            code = np.uint64(codes[c])
            if code < np.uint64(CODE_APART):
                whole_text = _SIGNED_WHOLE_TEXTS[code >> np.uint64(10)]
                fraction_text = _FRACTION_TEXTS[code & np.uint64(1023)]
                _store_word(out, n, whole_text)
                n += whole_text >> np.uint64(56)
                _store_word(out, n, fraction_text)
                n += fraction_text >> np.uint64(56)
            else:
                value = values[row, c]
                n = _write_decimal(out, n, value, _decimal_units(value, scale), units_per_one, groups, pad)
                out[n] = 44  # ","
                n += np.uint64(1)
        out[n - np.uint64(1)] = 93  # "]" over the last comma
        out[n] = 44
        n += np.uint64(1)
    last = n - np.uint64(count > 0)  # over the last comma, or after the "[" of an empty list
    out[last] = 93
    return last + np.uint64(1)


@njit(inline="always")
def _string_ends(strings):
    """Where each string's text ends in strings, orjson's text of a list of strings ("[" then the strings'
    texts, comma-separated, then "]"): a string's text ends at its first quote not escaped by a backslash."""
    ends = np.empty(len(strings) // 3, dtype=np.int64)  # '"",' per string at least
    count, i = 0, 1
    while i < len(strings) - 1:
        i += 1  # past the opening quote
        while strings[i] != 34:  # '"'
            i += 2 if strings[i] == 92 else 1  # a backslash and the character it escapes
        i += 1
        ends[count] = i
        count += 1
        i += 1  # past the comma
    return ends[:count]


@compiled(f"Tuple((uint8[::1], {I1}))(Array(uint8, 1, 'C', readonly=True), boolean, {F2}, int64, int64[:, ::1], {F4}, "
          f"{F4}, int64)", error_model="numpy")
def objects_json(strings, fallback, prob, prob_decimals, lane_index, xy, sigma, decimals):
    """Per object r of a batch (R objects, H modes), the JSON text orjson writes for
    {"id": ID, "fallback": F, "modes": [{"prob": P, "lane_id": L, "xy": XY, "sigma": SIGMA}, ...]}: ID the
    text of object r, L that of lane lane_index[r, h], null for -1 (strings: orjson's text of the list of the
    R objects' ids then the lanes' ids, so lane k is its string R + k), P prob (R, H) rounded to prob_decimals, XY and SIGMA the lists of xy (R, H, T, 2) and sigma (R, H, T, 3), each value a
    whole number of 10**-decimals (_write_decimal; decimals 0 to MAX_FIXED_DECIMALS). The texts,
    concatenated, and where each ends (R,); the text of an object with any other value (NaN, a finer value),
    a probability written with a longer exponent, or of every object for other decimals, is empty, for orjson
    to write that object instead.

    Each object's values are coded first (_value_codes, one vectorised loop per array), then written from the
    codes (_write_lists, inlined, with one return: numba counts no reference per list), a value coded
    CODE_APART from the value itself."""
    count, modes = prob.shape
    if not 0 <= decimals <= MAX_FIXED_DECIMALS:
        return np.empty(0, dtype=np.uint8), np.zeros(count, dtype=np.int64)
    scale, units_per_one, groups, pad = _decimal_format(decimals)
    prob_scale, prob_units_per_one, prob_groups, prob_pad = _decimal_format(prob_decimals)
    steps = xy.shape[2]
    # one flat row per object (explicit sizes: a reshape of 0 rows cannot infer them)
    xy_count, sigma_count = steps * xy.shape[3], steps * sigma.shape[3]  # a mode's values
    xy_rows, sigma_rows = xy.reshape(count, modes * xy_count), sigma.reshape(count, modes * sigma_count)
    xy_codes, sigma_codes = np.empty(xy_rows.shape[1], dtype=np.int32), np.empty(sigma_rows.shape[1], dtype=np.int32)
    word_wholes = WORD_WHOLES if groups == 1 else 0  # the tables hold fractions of 3 digits at most
    fixed = len(_ID) + len(_FALLBACK) + len(_FALSE) + len(_MODES) + 2
    text_ends = _string_ends(strings)  # string k's text: strings[text_ends[k - 1] + 1:text_ends[k]] (from 1 for k 0)
    longest_lane = len(_NULL)
    for k in range(count, len(text_ends)):
        longest_lane = max(longest_lane, text_ends[k] - (text_ends[k - 1] if k else 0))
    per_mode = (len(_PROB) + PROB_WIDTH + len(_LANE) + longest_lane + len(_XY) + len(_SIGMA) + 2
                + 2 * (2 + steps * 2) + steps * (xy.shape[3] + sigma.shape[3]) * VALUE_WIDTH)
    out = np.empty(len(strings) + count * (fixed + modes * per_mode) + 8, dtype=np.uint8)
    ends = np.empty(count, dtype=np.int64)
    n = 0
    for r in range(count):
        start = n
        decimal = _value_codes(xy_rows, r, xy_codes, scale, units_per_one, pad, word_wholes)
        decimal &= _value_codes(sigma_rows, r, sigma_codes, scale, units_per_one, pad, word_wholes)
        if not decimal:
            ends[r] = n  # no text: orjson writes this object
            continue
        n = _put(out, n, _ID, 0, len(_ID))
        n = _put(out, n, strings, text_ends[r - 1] + 1 if r else 1, text_ends[r])
        n = _put(out, n, _FALLBACK, 0, len(_FALLBACK))
        n = _put(out, n, _TRUE, 0, len(_TRUE)) if fallback else _put(out, n, _FALSE, 0, len(_FALSE))
        n = _put(out, n, _MODES, 0, len(_MODES))
        for h in range(modes):
            n = _put(out, n, _PROB, 0, len(_PROB))
            n = _write_probability(out, n, prob[r, h], prob_decimals, prob_scale, prob_units_per_one, prob_groups, prob_pad)
            if n < 0:
                break
            n = _put(out, n, _LANE, 0, len(_LANE))
            lane = lane_index[r, h]
            if lane < 0:
                n = _put(out, n, _NULL, 0, len(_NULL))
            else:
                n = _put(out, n, strings, text_ends[count + lane - 1] + 1, text_ends[count + lane])
            for part in range(2):  # the path, then the Gaussians: one inlined copy of _write_lists
                if part == 0:
                    n, codes, values = _put(out, n, _XY, 0, len(_XY)), xy_codes, xy_rows
                    first, length, width = h * xy_count, xy_count, xy.shape[3]
                else:
                    n, codes, values = _put(out, n, _SIGMA, 0, len(_SIGMA)), sigma_codes, sigma_rows
                    first, length, width = h * sigma_count, sigma_count, sigma.shape[3]
                n = np.int64(_write_lists(out, np.uint64(n), codes, values, r, first, length, width, scale, units_per_one,
                                          groups, pad))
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
