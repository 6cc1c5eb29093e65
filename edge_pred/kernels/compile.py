"""The decorator every kernel is compiled with, and the array types of their signatures."""

from __future__ import annotations

# numba's typeof of an array reads numpy.ma, which numpy loads lazily: imported here, not in a first frame (25 to 50 ms)
import numpy.ma  # noqa: F401
from numba import njit

F1, F2, F3 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]"  # C-contiguous arrays, as numba spells them
I1, B2 = "int64[::1]", "boolean[:, ::1]"


def compiled(signature: str, **options):
    """njit for one signature, compiled at import: loaded from numba's on-disk cache where one can be written
    (NUMBA_CACHE_DIR, next to the module, or ~/.cache), else compiled afresh at each start (serve's kernels: 49 to
    59 s of CPU on the 2-core machine, README) in a read-only install with no home and no NUMBA_CACHE_DIR."""
    def compile_(fn):
        try:
            return njit(signature, cache=True, nogil=True, **options)(fn)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return njit(signature, nogil=True, **options)(fn)
    return compile_
