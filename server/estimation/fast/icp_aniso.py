"""One numba pass per iteration of the anisotropic size fit (``icp_aniso.fit_anisotropic``,
issue 27): the trimmed correspondences, their Tukey weights, centroid and the 13-column
normal equations.

Why: the numpy version (``icp_aniso._equations``, the oracle) builds the (m, 13) Jacobian and
its weighted products in ~25 array operations per iteration on ~1 200 points, each a call's
overhead on a small array, plus the first iteration's untrimmed products: ~0.6 ms an
iteration, over half of the fit's ~9 ms on the full preset's fly (with_anisotropy was a third
of the ICP stage). Here the same sums are taken in one loop; they add in another order than
numpy's pairwise sums and BLAS, so the fit agrees with the oracle to rounding
(``tests/estimation/test_icp_aniso.py``). The first iteration's small solve stays numpy's;
the later iterations run whole in ``scale_loops`` (issue 27), which calls this pass: a change
here must touch that file too.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available
from server.estimation.fast.trim import centroid, matches, trimmed

FloatArray = npt.NDArray[np.float64]
Equations = tuple[
    int, npt.NDArray[np.int64], float, FloatArray | None, FloatArray, FloatArray, FloatArray | None
]
"""``icp_aniso._equations``'s answer (see there)."""


def _row(
    Y: FloatArray, N: FloatArray, i: int, q: int, c: FloatArray, E: FloatArray, J: FloatArray
) -> None:
    """``J`` (13,) the Jacobian row of point ``i`` matched to ``q`` about ``c``
    (``icp_aniso._jacobian``'s)."""
    ux, uy, uz = Y[i, 0] - c[0], Y[i, 1] - c[1], Y[i, 2] - c[2]
    nx, ny, nz = N[q, 0], N[q, 1], N[q, 2]
    J[0] = uy * nz - uz * ny
    J[1] = uz * nx - ux * nz
    J[2] = ux * ny - uy * nx
    J[3] = nx
    J[4] = ny
    J[5] = nz
    ne0 = nx * E[0, 0] + ny * E[1, 0] + nz * E[2, 0]
    ne1 = nx * E[0, 1] + ny * E[1, 1] + nz * E[2, 1]
    ne2 = nx * E[0, 2] + ny * E[1, 2] + nz * E[2, 2]
    ue0 = ux * E[0, 0] + uy * E[1, 0] + uz * E[2, 0]
    ue1 = ux * E[0, 1] + uy * E[1, 1] + uz * E[2, 1]
    ue2 = ux * E[0, 2] + uy * E[1, 2] + uz * E[2, 2]
    J[6] = ne0 * ue0
    J[7] = ne1 * ue1
    J[8] = ne2 * ue2
    J[9] = 1.0
    J[10] = ne0 * ue1 + ne1 * ue0
    J[11] = ne0 * ue2 + ne2 * ue0
    J[12] = ne1 * ue2 + ne2 * ue1


def _accumulate(
    Y: FloatArray,
    N: FloatArray,
    j: Any,
    rows: Any,
    count: int,
    c: FloatArray,
    E: FloatArray,
    w: FloatArray,
    r: FloatArray,
    A: FloatArray,
    b: FloatArray,
) -> None:
    """A += Σ w J Jᵀ, b -= Σ w J r over ``rows[:count]``."""
    J = np.empty(13)
    for k in range(count):
        i = rows[k]
        _row(Y, N, i, j[i], c, E, J)
        for a in range(13):
            ja = J[a] * w[k]
            for e in range(a, 13):
                A[a, e] += ja * J[e]
            b[a] -= ja * r[k]
    for a in range(13):
        for e in range(a):
            A[a, e] = A[e, a]


def _kernel(
    Y: FloatArray,
    d: FloatArray,
    j: Any,
    Q: FloatArray,
    N: FloatArray,
    E: FloatArray,
    first: bool,
    trim: float,
    min_sigma: float,
    offset: float,
) -> tuple[int, Any, float, FloatArray, FloatArray, FloatArray, FloatArray]:
    """(matches, kept indices, rmse, A (13x13), b (13), centroid, the untrimmed matches'
    JᵀJ about their mean (``first`` only)); matches < 10: nothing else computed."""
    near, cnt, r = matches(Y, d, j, Q, N, offset)
    A = np.zeros((13, 13))
    b = np.zeros(13)
    S = np.zeros((13, 13))
    if cnt < 10:
        return cnt, near[:0], math.nan, A, b, np.zeros(3), S
    if first:
        g = centroid(Y, near, cnt)
        _accumulate(Y, N, j, near, cnt, g, E, np.ones(cnt), r, S, np.zeros(13))
    kept, rk, w, nk, rmse, c = trimmed(Y, near, r, cnt, trim, min_sigma)
    if nk < 10:
        return cnt, kept[:nk], rmse, A, b, c, S
    _accumulate(Y, N, j, kept, nk, c, E, w, rk, A, b)
    return cnt, kept[:nk], rmse, A, b, c, S


if available:
    import numba

    _row = numba.njit(nogil=True, cache=True, inline="always")(_row)
    _accumulate = numba.njit(nogil=True, cache=True)(_accumulate)
    _kernel = numba.njit(nogil=True, cache=True)(_kernel)


def equations(
    Y: FloatArray,
    d: FloatArray,
    j: npt.NDArray[np.intp],
    Q: FloatArray,
    N: FloatArray,
    E: FloatArray,
    *,
    first: bool,
    offset: float,
    trim_sigmas: float,
    min_sigma_mm: float,
) -> Equations:
    """``icp_aniso._equations`` in one pass (the same arguments and result, to rounding)."""
    cnt, kept, rmse, A, b, c, S = _kernel(
        np.ascontiguousarray(Y), d, np.ascontiguousarray(j), Q, N, np.ascontiguousarray(E),
        bool(first), float(trim_sigmas), float(min_sigma_mm), float(offset),
    )  # fmt: skip
    A0 = S if first else None
    if len(kept) < 10:
        return cnt, kept, rmse, None, b, c, A0
    return cnt, kept, rmse, A, b, c, A0


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        rng = np.random.default_rng(0)
        Y = rng.normal(size=(20, 3))
        N = np.tile([0.0, 0.0, 1.0], (20, 1))
        _kernel(Y, np.zeros(20), np.arange(20), Y + 0.01, N, np.eye(3), True, 3.0, 0.002, 0.0)
    return time.perf_counter() - t0
