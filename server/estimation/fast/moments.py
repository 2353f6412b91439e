"""A cloud's centroid, plain or weighted, in one pass (issue 27): numpy's ``P.mean(axis=0)``
and ``(w[:, None] * P).sum(axis=0)`` of an (n, 3) array walk it through the reduction
machinery's strided inner loop (~0.06 ms for 5 700 points, a temporary of n x 3 more for the
weighted one), six times a scan in ``pca_support`` alone. numpy sums a C-contiguous array's
axis 0 row by row, each column in turn (no pairwise blocks across rows: that is the 1-D
contiguous sum's), so the same sequential sums here are the same floats to the bit
(``tests/estimation/test_moments_fast.py`` holds them to numpy on random clouds of every
scale). Anything else (another layout, dtype or shape) goes to numpy itself."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

F64 = npt.NDArray[np.float64]


def _column_sums(P: Any, out: Any) -> None:
    """``out[j]`` = the sum of ``P[:, j]``, added in row order (numpy's axis-0 order)."""
    for j in range(P.shape[1]):
        out[j] = 0.0
    for i in range(P.shape[0]):
        for j in range(P.shape[1]):
            out[j] += P[i, j]


def _weighted_sums(P: Any, w: Any, out: Any) -> None:
    """``out[j]`` = the sum of ``w[i] * P[i, j]``, in row order: each product rounded first, as
    numpy's temporary holds it (no fused multiply-add: numba contracts none without
    ``fastmath``)."""
    for j in range(P.shape[1]):
        out[j] = 0.0
    for i in range(P.shape[0]):
        wi = w[i]
        for j in range(P.shape[1]):
            out[j] += wi * P[i, j]


if available:
    _column_sums = jit(_column_sums)
    _weighted_sums = jit(_weighted_sums)


def _rows(P: npt.NDArray[Any]) -> bool:
    """Whether ``P`` is the layout whose axis-0 sums the kernels reproduce."""
    return (
        available and P.ndim == 2 and P.dtype == np.float64 and P.flags.c_contiguous and len(P) > 0
    )


def mean_rows(P: F64) -> F64:
    """``P.mean(axis=0)``, the same floats (numpy's own for another layout)."""
    if not _rows(P):
        return np.asarray(P.mean(axis=0), dtype=np.float64)
    out = np.empty(P.shape[1], np.float64)
    _column_sums(P, out)
    return out / len(P)  # numpy's mean: the sums divided by the count


def weighted_sum_rows(P: F64, w: F64) -> F64:
    """``(w[:, None] * P).sum(axis=0)``, the same floats (numpy's own for another layout)."""
    w = np.asarray(w)
    ok = w.ndim == 1 and w.dtype == np.float64 and len(w) == len(P)
    if not (ok and _rows(P)):
        return np.asarray((w[:, None] * P).sum(axis=0), dtype=np.float64)
    out = np.empty(P.shape[1], np.float64)
    _weighted_sums(P, w, out)
    return out


def warm_up() -> float:
    """Compile (or load) the kernels; seconds."""
    t0 = time.perf_counter()
    if available:
        P = np.ones((4, 3))
        mean_rows(P)
        weighted_sum_rows(P, np.ones(4))
    return time.perf_counter() - t0
