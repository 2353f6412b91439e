"""The median of a value per bin in one numba pass (issue 27): the motion reading's per-B-scan
offsets (``motion_fit._medians``, the oracle: a ``lexsort`` of all the values by bin and value,
~0.4 ms of its ~0.45 on the full preset's fly's 5 900 points). Here the values are bucketed by
bin (a counting sort) and each bin's few dozen sorted alone: the same medians to the bit (a
median is the middle of the sorted values, however they were sorted)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available

FloatArray = npt.NDArray[np.float64]


def _kernel(b: npt.NDArray[np.int64], v: FloatArray, nb: int, min_count: int) -> FloatArray:
    out = np.full(nb, np.nan)
    starts = np.zeros(nb + 1, np.int64)
    for i in range(len(b)):
        starts[b[i] + 1] += 1
    for k in range(nb):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    bucketed = np.empty(len(b))
    for i in range(len(b)):
        bucketed[fill[b[i]]] = v[i]
        fill[b[i]] += 1
    for k in range(nb):
        s, e = starts[k], starts[k + 1]
        if e - s >= min_count:
            part = np.sort(bucketed[s:e])
            n = e - s
            out[k] = 0.5 * (part[(n - 1) // 2] + part[n // 2])
    return out


if available:
    import numba

    _kernel = numba.njit(nogil=True, cache=True)(_kernel)


def bin_medians(b: npt.NDArray[np.int64], v: FloatArray, nb: int, *, min_count: int) -> FloatArray:
    """(nb,) the median of ``v`` per bin ``b`` (0 .. nb - 1), NaN with under ``min_count``."""
    b = np.ascontiguousarray(b, np.int64)
    return np.asarray(_kernel(b, np.ascontiguousarray(v, np.float64), nb, min_count))


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        bin_medians(np.array([0, 0, 1]), np.array([1.0, 2.0, 3.0]), 2, min_count=1)
    return time.perf_counter() - t0
