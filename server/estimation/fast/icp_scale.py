"""One numba pass per iteration of the scale fit (``icp_scale.fit_similarity``, issue 11
point 3): the trimmed correspondences, their Tukey weights, centroid and normal equations.

Why: the numpy version (``icp_scale._equations``, the oracle) runs ~30 array operations on
~1 200 points per iteration, each a call's overhead on a small array: ~0.5 ms an iteration,
4 ms of the 6 the fit took with its nearest-point queries already on a cell grid. Here the
same sums are taken in one loop (the median by numpy's own in numba's ``np.median``); they
add in another order than numpy's pairwise sums and BLAS, so the fit agrees with the oracle
to rounding (``tests/estimation/test_nearest.py``), which the trimming's flicker leaves
well below the fit's scan-to-scan scatter. The small solves (6 to 8 parameters) of the first
iteration stay numpy's (``fit_similarity``); the later iterations run whole in
``scale_loops`` (issue 27), which calls this pass: a change here must touch that file too.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available
from server.estimation.fast.trim import centroid, matches, trimmed
from server.estimation.scale_fit import Equations, ScaleFitParams, Sensitivity

FloatArray = npt.NDArray[np.float64]


def _kernel(
    Y: FloatArray,
    d: FloatArray,
    j: Any,
    Q: FloatArray,
    N: FloatArray,
    first: bool,
    trim: float,
    min_sigma: float,
    offset: float,
) -> tuple[int, Any, float, FloatArray, FloatArray, FloatArray, FloatArray]:
    """(matches, kept indices, rmse, A (8x8), b (8), centroid, the untrimmed matches' J^T J
    for the sensitivities (``first`` only)); matches < 10: nothing else computed. The
    residual is n . (y - q) + ``offset``."""
    near, cnt, r = matches(Y, d, j, Q, N, offset)
    A = np.zeros((8, 8))
    b = np.zeros(8)
    S = np.zeros((8, 8))
    if cnt < 10:
        return cnt, near[:0], math.nan, A, b, np.zeros(3), S
    if first:  # J^T J of [u x n, n, u . n, 1] about the matches' centroid, unweighted
        g = centroid(Y, near, cnt)
        _accumulate(Y, N, j, near, cnt, g, np.ones(cnt), r, S, np.zeros(8))
    kept, rk, w, nk, rmse, c = trimmed(Y, near, r, cnt, trim, min_sigma)
    if nk < 10:
        return cnt, kept[:nk], rmse, A, b, c, S
    _accumulate(Y, N, j, kept, nk, c, w, rk, A, b)
    return cnt, kept[:nk], rmse, A, b, c, S


def _accumulate(
    Y: FloatArray,
    N: FloatArray,
    j: Any,
    rows: Any,
    count: int,
    centre: FloatArray,
    w: FloatArray,
    r: FloatArray,
    A: FloatArray,
    b: FloatArray,
) -> None:
    """A += Σ w J J^T, b -= Σ w J r over ``rows[:count]``, J = [u x n, n, u . n, 1],
    u = y - centre."""
    J = np.empty(8)
    for k in range(count):
        i = rows[k]
        q = j[i]
        ux, uy, uz = Y[i, 0] - centre[0], Y[i, 1] - centre[1], Y[i, 2] - centre[2]
        nx, ny, nz = N[q, 0], N[q, 1], N[q, 2]
        J[0] = uy * nz - uz * ny
        J[1] = uz * nx - ux * nz
        J[2] = ux * ny - uy * nx
        J[3] = nx
        J[4] = ny
        J[5] = nz
        J[6] = ux * nx + uy * ny + uz * nz
        J[7] = 1.0
        for a in range(8):
            ja = J[a] * w[k]
            for e in range(a, 8):
                A[a, e] += ja * J[e]
            b[a] -= ja * r[k]
    for a in range(8):
        for e in range(a):
            A[a, e] = A[e, a]


if available:
    import numba

    _accumulate = numba.njit(nogil=True, cache=True)(_accumulate)
    _kernel = numba.njit(nogil=True, cache=True)(_kernel)


def equations(
    Y: FloatArray,
    d: FloatArray,
    j: npt.NDArray[np.intp],
    Q: FloatArray,
    N: FloatArray,
    *,
    first: bool,
    offset: float,
    params: ScaleFitParams,
) -> Equations | None:
    """``icp_scale._equations`` in one pass (the same arguments and result, to rounding)."""
    cnt, kept, rmse, A, b, c, S = _kernel(
        np.ascontiguousarray(Y), d, np.ascontiguousarray(j), Q, N, bool(first),
        float(params.trim_sigmas), float(params.min_sigma_mm), float(offset),
    )  # fmt: skip
    if cnt < 10:
        return None
    sensitivity = Sensitivity.of(S, cnt) if first else None
    if len(kept) < 10:
        return Equations(kept, rmse, None, np.zeros(0), np.zeros(3), sensitivity)
    return Equations(kept, rmse, A, b, c, sensitivity)


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        rng = np.random.default_rng(0)
        Y = rng.normal(size=(20, 3))
        N = np.tile([0.0, 0.0, 1.0], (20, 1))
        _kernel(Y, np.zeros(20), np.arange(20), Y + 0.01, N, True, 3.0, 0.002, 0.0)
    return time.perf_counter() - t0
