"""The least-squares depth plane z = a·x + b·y + c of the plate's returns
(``platform_shift._deepest``) by its normal equations' sums in one pass (issue 27), instead of
``np.linalg.lstsq``'s SVD of an (n, 3) copy, twice a scan (the second over the returns at or
beyond a residual's threshold, read where they lie, without the masked copy). A full-rank fit
over a field a few mm across: the same plane to float rounding (~1e-15 mm in the tests,
``tests/estimation/test_speed_oracles_2d.py`` holds it to 1e-12). Caching as
``surface_fast``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

F64 = npt.NDArray[np.float64]


def _sums(P: Any, r: Any, at_least: float, G: Any, v: Any) -> None:
    """AᵀA into ``G`` (3, 3) and Aᵀz into ``v`` (3,) (A's rows: x, y, 1 of ``P``'s rows; z its
    third column), over the rows whose ``r`` is at least ``at_least``. The sums are taken
    about the rows' first x, y (a shift the solve undoes exactly in ``solve``): the squares
    of x, y ~5 mm then keep their digits."""
    x0, y0 = P[0, 0], P[0, 1]
    n = sx = sy = sxx = sxy = syy = sz = sxz = syz = 0.0
    for i in range(P.shape[0]):
        if r[i] >= at_least:
            x, y, z = P[i, 0] - x0, P[i, 1] - y0, P[i, 2]
            n += 1.0
            sx += x
            sy += y
            sxx += x * x
            sxy += x * y
            syy += y * y
            sz += z
            sxz += x * z
            syz += y * z
    G[0, 0], G[0, 1], G[0, 2] = sxx, sxy, sx
    G[1, 0], G[1, 1], G[1, 2] = sxy, syy, sy
    G[2, 0], G[2, 1], G[2, 2] = sx, sy, n
    v[0], v[1], v[2] = sxz, syz, sz


if available:
    _sums = jit(_sums)


def depth_plane(P: F64, r: F64 | None = None, at_least: float = -np.inf) -> F64:
    """(3,) a, b, c of the least-squares z = a·x + b·y + c of the rows of ``P`` whose ``r``
    is at least ``at_least`` (all rows: ``r`` None)."""
    P = np.ascontiguousarray(P, np.float64)
    r = np.zeros(len(P)) if r is None else np.ascontiguousarray(r, np.float64)
    G, v = np.empty((3, 3)), np.empty(3)
    _sums(P, r, float(at_least), G, v)
    a, b, c = np.linalg.solve(G, v)
    return np.array([a, b, c - a * P[0, 0] - b * P[0, 1]])


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    t0 = time.perf_counter()
    if available:
        depth_plane(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.1], [0.0, 1.0, 1.2], [1.0, 1.0, 1.3]]))
    return time.perf_counter() - t0
