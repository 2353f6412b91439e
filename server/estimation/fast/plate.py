"""The plate's reading (``plate_motion``) as numba kernels (issue 27): each B-scan's sums of
its plate residuals in one pass a round, no masked copies (the plain code's ``np.bincount``
adds in index order, as the loop does: the same sums to the bit); and the plate plane's
least-squares refit by its normal equations' sums in one pass (numpy's BLAS took ~0.35 ms
for each 3 x 3 product of 30 000 points; the sums in another order: the same plane within
float rounding, ``tests/estimation/test_speed_oracles.py`` holds the offsets to 1e-12 mm);
and the points of the B-scans' rows read, walked where they lie (``SurfaceMap.points`` of a
mask of them walked the whole grid twice: the same points in the same order).
Caching as ``surface_fast``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

F64 = npt.NDArray[np.float64]


def _bscan_sums(r: Any, j: Any, refine_mm: float, n: Any, s1: Any, s2: Any, mean: Any) -> None:
    """``plate_motion._per_bscan``'s two rounds: per B-scan the count, sum and sum of squares
    of its residuals, the second round's of those within ``refine_mm`` of the first's
    ``mean`` (scratch: the kernels allocate nothing, ``jit``)."""
    ny = n.shape[0]
    for rnd in range(2):
        for b in range(ny):
            n[b] = 0.0
            s1[b] = 0.0
            s2[b] = 0.0
        for i in range(r.shape[0]):
            b = j[i]
            if rnd == 0 or abs(r[i] - mean[b]) < refine_mm:
                n[b] += 1.0
                s1[b] += r[i]
                s2[b] += r[i] * r[i]
        for b in range(ny):
            mean[b] = s1[b] / max(n[b], 1.0)


def _normal_equations(P: Any, r: Any, best: Any, half_mm: float, G: Any, v: Any) -> None:
    """The sums of the least squares of r = c0 + c1·x + c2·y over the points within
    ``half_mm`` of ``best``'s plane (x, y: ``P``'s first two columns, read where they lie):
    ``G`` (3, 3) = AᵀA and ``v`` (3,) = Aᵀr."""
    n = sx = sy = sxx = sxy = syy = sr = sxr = syr = 0.0
    x, y = P[:, 0], P[:, 1]
    for i in range(r.shape[0]):
        if abs(r[i] - (best[0] + x[i] * best[1] + y[i] * best[2])) < half_mm:
            n += 1.0
            sx += x[i]
            sy += y[i]
            sxx += x[i] * x[i]
            sxy += x[i] * y[i]
            syy += y[i] * y[i]
            sr += r[i]
            sxr += x[i] * r[i]
            syr += y[i] * r[i]
    G[0, 0], G[0, 1], G[0, 2] = n, sx, sy
    G[1, 0], G[1, 1], G[1, 2] = sx, sxx, sxy
    G[2, 0], G[2, 1], G[2, 2] = sy, sxy, syy
    v[0], v[1], v[2] = sr, sxr, syr


def _row_points(k: Any, depth: Any, x: Any, y: Any, step: int, pts: Any, col: Any) -> int:
    """``SurfaceMap.points`` of every ``step``-th row: (x, y, depth) and the column j of the
    A-scans with a surface (``k`` >= 0) into ``pts``, ``col``, row-major; how many."""
    n = 0
    for i in range(0, k.shape[0], step):
        for j in range(k.shape[1]):
            if k[i, j] >= 0:
                pts[n, 0] = x[i]
                pts[n, 1] = y[j]
                pts[n, 2] = depth[i, j]
                col[n] = j
                n += 1
    return n


if available:
    _row_points = jit(_row_points)
    _bscan_sums = jit(_bscan_sums)
    _normal_equations = jit(_normal_equations)


def bscan_sums(r: F64, j: npt.NDArray[np.intp], ny: int, refine_mm: float) -> tuple[F64, F64, F64]:
    """(ny,) each B-scan's count, sum and sum of squares after the second round."""
    n, s1, s2, mean = np.empty(ny), np.empty(ny), np.empty(ny), np.zeros(ny)
    r = np.ascontiguousarray(r, np.float64)
    _bscan_sums(r, np.ascontiguousarray(j, np.intp), refine_mm, n, s1, s2, mean)
    return n, s1, s2


def normal_equations(P: F64, r: F64, best: F64, half_mm: float) -> tuple[F64, F64, int]:
    """AᵀA, Aᵀr of the points within ``half_mm`` of ``best`` (A's rows: 1, x, y; x, y: the
    first two columns of ``P``, (n, >= 2), not copied out: 4 copies of 30 000 a plate), and
    their count."""
    G, v = np.empty((3, 3)), np.empty(3)
    _normal_equations(
        np.ascontiguousarray(P, np.float64),
        np.ascontiguousarray(r, np.float64),
        np.ascontiguousarray(best, np.float64),
        half_mm,
        G,
        v,
    )
    return G, v, int(G[0, 0])


def row_points(
    k_index: npt.NDArray[np.int32],
    depth_mm: npt.NDArray[np.float64],
    x_mm: F64,
    y_mm: F64,
    step: int,
) -> tuple[F64, npt.NDArray[np.intp]]:
    """(n, 3) the surface's points of rows 0, ``step``, 2·``step`` … and their (n,) columns
    (the B-scans), row-major (``SurfaceMap.points`` of a mask of those rows)."""
    nx, ny = k_index.shape
    size = -(-nx // step) * ny
    pts, col = np.empty((size, 3), np.float64), np.empty(size, np.intp)
    n = _row_points(
        np.ascontiguousarray(k_index),
        np.ascontiguousarray(depth_mm, np.float64),
        np.ascontiguousarray(x_mm, np.float64),
        np.ascontiguousarray(y_mm, np.float64),
        int(step),
        pts,
        col,
    )
    return pts[:n], col[:n]


def warm_up() -> float:
    """Compile (or load) the kernels; seconds."""
    t0 = time.perf_counter()
    if available:
        r = np.array([0.0, 0.001, 0.002, 0.0])
        bscan_sums(r, np.array([0, 1, 1, 0]), 2, 0.004)
        normal_equations(np.column_stack([r, r[::-1]]), r, np.zeros(3), 0.004)
        row_points(np.zeros((3, 2), np.int32), np.zeros((3, 2)), np.zeros(3), np.zeros(2), 2)
    return time.perf_counter() - t0
