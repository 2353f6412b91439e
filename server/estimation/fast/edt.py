"""The exact Euclidean distance transform of a 2D mask in numba (issue 27): ``pca``'s shared
support takes one of the laid cloud's footprint each weighting round (``pca_support``), and
scipy's ``distance_transform_edt`` (a feature transform, then the distances from its (2, n, m)
indices) took ~1 ms of it on the full preset's fly, two rounds an estimate.

Here Felzenszwalb and Huttenlocher's separable transform (the lower envelope of parabolas,
along the columns then along the rows) gives each cell's squared distance to the nearest
empty cell, an integer, exactly; its square root is scipy's to the bit (scipy's is the square
root of the same integer: its nearest empty cell may be another at the same distance).
``tests/estimation/test_pca_support.py`` compares them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

FloatArray = npt.NDArray[np.float64]
_FAR = 1e18
"""A cell with no empty cell along its line yet (beyond any grid's squared distance)."""


def _envelope(f: Any, n: int, d: Any, v: Any, z: Any) -> None:
    """``d[q]`` = min over p of (q - p)² + ``f[p]``, q < ``n`` (the 1D squared transform)."""
    k = 0
    v[0] = 0
    z[0] = -math.inf
    z[1] = math.inf
    for q in range(1, n):
        p = v[k]
        s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * q - 2.0 * p)
        while s <= z[k]:  # q's parabola hides p's from z[k] on: p leaves the envelope
            k -= 1  # (never below 0: z[0] is -inf)
            p = v[k]
            s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * q - 2.0 * p)
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = math.inf
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        d[q] = (q - p) * (q - p) + f[p]


def _edt(mask: Any, out: Any, f: Any, d: Any, v: Any, z: Any) -> None:
    """``out``: the transform of ``mask``; the rest scratch of its longer side (``z``: + 1)."""
    nx, ny = mask.shape
    for j in range(ny):  # along each column: the distance to the column's empty cells
        for i in range(nx):
            f[i] = _FAR if mask[i, j] else 0.0
        _envelope(f, nx, d, v, z)
        for i in range(nx):
            out[i, j] = d[i]
    for i in range(nx):  # then along each row, over those
        for j in range(ny):
            f[j] = out[i, j]
        _envelope(f, ny, d, v, z)
        for j in range(ny):
            out[i, j] = math.sqrt(d[j]) if d[j] < _FAR else math.inf


if available:
    _envelope = jit(_envelope)
    _edt = jit(_edt)


def distance_transform(mask: npt.NDArray[np.bool_]) -> FloatArray:
    """Each cell's distance to the nearest cell not in ``mask`` (0 there), as scipy's
    ``distance_transform_edt(mask)``; ``inf`` everywhere where no cell is empty (scipy's
    answer then is another)."""
    out = np.empty(mask.shape)
    m = max(mask.shape)
    _edt(np.ascontiguousarray(mask, dtype=np.bool_), out, np.empty(m), np.empty(m),
         np.empty(m, np.int64), np.empty(m + 1))  # fmt: skip
    return out


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        distance_transform(np.eye(3, dtype=bool))
    return time.perf_counter() - t0
