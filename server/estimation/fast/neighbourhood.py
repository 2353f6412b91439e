"""Sums of a value over each centre's neighbours within a radius, in one numba pass (issue 27):
the deformation's local means (``deformation.correlated_residual_um``).

Why: its two KD-trees and ``sparse_distance_matrix`` (all the pairs as a record array, then
three ``bincount``s) took ~1.2-1.8 ms an estimate on the full preset's fly for 200 centres
and 1 500 points; the same sums by a plain double loop over them take a fraction of it (300 000
squared distances, no allocation). The pairs are the same (distance within the radius, the
radius included: ``sparse_distance_matrix``'s); the sums add in another order, so they agree
with the KD-tree's to rounding (``tests/estimation/test_deformation.py``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from server.estimation.fast.jit import available, jit

FloatArray = npt.NDArray[np.float64]


def _sums(
    C: FloatArray, Y: FloatArray, v: FloatArray, r2: float, n: FloatArray, s1: FloatArray,
    s2: FloatArray,
) -> None:  # fmt: skip
    for c in range(C.shape[0]):
        cx, cy, cz = C[c, 0], C[c, 1], C[c, 2]
        a = b = e = 0.0
        for p in range(Y.shape[0]):
            dx, dy, dz = Y[p, 0] - cx, Y[p, 1] - cy, Y[p, 2] - cz
            if dx * dx + dy * dy + dz * dz <= r2:
                a += 1.0
                b += v[p]
                e += v[p] * v[p]
        n[c], s1[c], s2[c] = a, b, e


if available:
    _sums = jit(_sums)


def neighbour_sums(
    centres_mm: FloatArray, points_mm: FloatArray, values: FloatArray, *, radius_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per centre: the count of ``points_mm`` within ``radius_mm`` (included), the sum of their
    ``values`` and of their squares; numba's double loop, else ``neighbour_sums_plain``."""
    if not available:
        return neighbour_sums_plain(centres_mm, points_mm, values, radius_mm=radius_mm)
    C = np.ascontiguousarray(centres_mm, dtype=np.float64)
    Y = np.ascontiguousarray(points_mm, dtype=np.float64)
    v = np.ascontiguousarray(values, dtype=np.float64)
    n, s1, s2 = np.empty(len(C)), np.empty(len(C)), np.empty(len(C))
    _sums(C, Y, v, float(radius_mm) ** 2, n, s1, s2)
    return n, s1, s2


def neighbour_sums_plain(
    centres_mm: FloatArray, points_mm: FloatArray, values: FloatArray, *, radius_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``neighbour_sums`` by two KD-trees' pairs (the oracle)."""
    pairs = cKDTree(centres_mm).sparse_distance_matrix(
        cKDTree(points_mm), radius_mm, output_type="ndarray"
    )
    i, v = pairs["i"], values[pairs["j"]]
    m = len(centres_mm)
    n = np.bincount(i, minlength=m).astype(np.float64)
    s1 = np.bincount(i, weights=v, minlength=m).astype(np.float64)
    return n, s1, np.bincount(i, weights=v * v, minlength=m).astype(np.float64)


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        neighbour_sums(np.zeros((1, 3)), np.eye(3), np.ones(3), radius_mm=1.0)
    return time.perf_counter() - t0
