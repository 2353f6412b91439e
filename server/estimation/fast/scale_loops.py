"""The scale fits' iterations after their first, each whole fit's loop in one numba call
(issue 27): the moved source, its nearest reference points on the reference's ``CellIndex``,
the trimmed, weighted normal equations (``fast.icp_scale`` / ``fast.icp_aniso``'s passes),
the small solve and the update, for ``icp_scale.fit_similarity`` (``similarity``) and
``icp_aniso.fit_anisotropic`` (``anisotropic``).

Why: on the bench's full preset (fly, ``rig``) the two fits run 16 iterations an estimate,
and the Python and the small numpy between their kernels (the transform, the query's set-up,
the solve, the rotation, the update) were about half the ICP stage's time (notes
s10/pipe-icp2). The first iteration stays the caller's: it may recall a remembered query
(the similarity fit's first matching is the anisotropic fit's) and it decides which
parameters the view tells (``Sensitivity``, ``choose_scales``). The plain loops stay the
callers' (with a ``cKDTree``, or ``fast=False``): their oracle. The transform, the sums and
the solve round otherwise than BLAS and LAPACK, so the fits agree with them to rounding
(``tests/estimation/test_scale_loops.py``).

Numba's cache knows a kernel by its own file's stamp: a change to a kernel this one calls
(``nearest._query``, ``trim``, ``icp_scale``'s or ``icp_aniso``'s passes) must touch this
file too."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast import icp_aniso as aniso_pass
from server.estimation.fast import icp_scale as scale_pass
from server.estimation.fast import nearest
from server.estimation.fast.jit import available

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_PAIRS = ((0, 1), (0, 2), (1, 2))


def _rotation(omega: FloatArray) -> FloatArray:
    """``icp_scale.rotation_of`` (Rodrigues)."""
    angle = math.sqrt(omega[0] * omega[0] + omega[1] * omega[1] + omega[2] * omega[2])
    R = np.eye(3)
    if angle < 1e-12:
        return R
    k0, k1, k2 = omega[0] / angle, omega[1] / angle, omega[2] / angle
    K = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
    sn, cs = math.sin(angle), 1.0 - math.cos(angle)
    for a in range(3):
        for b in range(3):
            kk = K[a, 0] * K[0, b] + K[a, 1] * K[1, b] + K[a, 2] * K[2, b]
            R[a, b] += sn * K[a, b] + cs * kk
    return R


def _mul(A: FloatArray, B: FloatArray) -> FloatArray:
    """A @ B of two 3x3."""
    C = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            C[a, b] = A[a, 0] * B[0, b] + A[a, 1] * B[1, b] + A[a, 2] * B[2, b]
    return C


def _mv(A: FloatArray, v: FloatArray) -> FloatArray:
    """A @ v (3x3, 3)."""
    out = np.zeros(3)
    for a in range(3):
        out[a] = A[a, 0] * v[0] + A[a, 1] * v[1] + A[a, 2] * v[2]
    return out


def _moved(X: FloatArray, L: FloatArray, t: FloatArray) -> FloatArray:
    """X @ L.T + t."""
    Y = np.empty_like(X)
    for i in range(X.shape[0]):
        for a in range(3):
            Y[i, a] = L[a, 0] * X[i, 0] + L[a, 1] * X[i, 1] + L[a, 2] * X[i, 2] + t[a]
    return Y


def _nearest(Y: FloatArray, ix: Any, k: int) -> tuple[FloatArray, IntArray]:
    """``CellIndex.query`` of ``Y`` within iteration ``k``'s bound (``ix``: ``_Index.pack``)."""
    by_cell, order, starts, origin, dims, cell, offsets, lb2, seg, bounds, columns = ix
    d = np.empty(Y.shape[0])
    j = np.empty(Y.shape[0], np.int64)
    a, b = seg[k], seg[k + 1]
    nearest._query(
        Y, by_cell, order, starts, origin, dims, cell, offsets[a:b], lb2[a:b],
        bounds[k] ** 2, columns, d, j,
    )  # fmt: skip
    return d, j


def _solve(A: FloatArray, b: FloatArray) -> tuple[bool, Any]:
    """(solved, x) of (A + 1e-12 I) x = b; False where LAPACK finds it singular."""
    M = A + 1e-12 * np.eye(A.shape[0])
    try:
        return True, np.linalg.solve(M, b)
    except Exception:  # numba raises LinAlgError's text as a plain exception
        return False, np.zeros(A.shape[0])


def similarity(
    X: FloatArray, Q: FloatArray, N: FloatArray, ix: Any, R: FloatArray, t: FloatArray,
    s: float, offset: float, cols: IntArray, first: int, last: int, final: float,
    trim: float, min_sigma: float,
) -> tuple[
    FloatArray, FloatArray, float, float, int, int, Any, float, FloatArray, bool
]:  # fmt: skip
    """Iterations ``first``..``last`` of ``fit_similarity``'s loop from its state: (R, t,
    s, offset, the iterations run, how many reached their equations (their kept and rmse
    taken), the last kept, rmse, A (8x8) and whether it was solved for)."""
    kept = np.zeros(0, np.int64)
    rmse, A, has_A, reached, it = math.nan, np.zeros((8, 8)), False, 0, first - 1
    for it in range(first, last + 1):
        k = it - first
        sR = s * R
        Y = _moved(X, sR, t)
        d, j = _nearest(Y, ix, k)
        cnt, kept_it, rmse_it, A_it, b, c, _ = scale_pass._kernel(
            Y, d, j, Q, N, False, trim, min_sigma, offset
        )
        if cnt < 10:
            break
        reached, kept, rmse, A, has_A = reached + 1, kept_it, rmse_it, A_it, kept_it.shape[0] >= 10
        if not has_A:
            break
        m = cols.shape[0]
        Ac = np.empty((m, m))
        bc = np.empty(m)
        for p in range(m):
            bc[p] = b[cols[p]]
            for q in range(m):
                Ac[p, q] = A_it[cols[p], cols[q]]
        ok, x = _solve(Ac, bc)
        if not ok:
            break
        delta = np.zeros(8)
        for p in range(m):
            delta[cols[p]] = x[p]
        R_w = _rotation(delta[:3])
        ds = delta[6]
        u = _mv(R_w, t - c)
        t = c + (1.0 + ds) * u + delta[3:6]
        R, s = _mul(R_w, R), s * (1.0 + ds)
        offset = offset + delta[7]
        settled = (
            np.sqrt(np.sum(delta[:3] ** 2)) < 1e-6
            and np.sqrt(np.sum(delta[3:6] ** 2)) < 1e-5
            and abs(delta[6]) < 1e-6
            and abs(delta[7]) < 1e-6
        )
        if settled and ix[9][k + 1] <= final:
            break
    return R, t, s, offset, it, reached, kept, rmse, A, has_A


def _strain(ds: FloatArray, E: FloatArray) -> FloatArray:
    """``icp_aniso._strain``: E S Eᵀ of the increments (3 axes, 3 shears)."""
    S = np.zeros((3, 3))
    for a in range(3):
        S[a, a] = ds[a]
    for k in range(3):
        a, b = _PAIRS[k]
        S[a, b] = ds[3 + k]
        S[b, a] = ds[3 + k]
    ET = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            ET[a, b] = E[b, a]
    return _mul(_mul(E, S), ET)


def anisotropic(
    X: FloatArray, Q: FloatArray, N: FloatArray, E: FloatArray, ix: Any, L: FloatArray,
    t: FloatArray, offset: float, P: FloatArray, mix: FloatArray, use_offset: bool,
    first: int, last: int, final: float, trim: float, min_sigma: float,
) -> tuple[FloatArray, FloatArray, float, int, int, Any, float]:  # fmt: skip
    """Iterations ``first``..``last`` of ``fit_anisotropic``'s loop from its state (``P`` its
    13xk projection, ``mix`` its (m, 6) scale mix, m = 0: none): (L, t, offset, the
    iterations run, how many reached their equations, the last kept and rmse)."""
    kept = np.zeros(0, np.int64)
    rmse, reached, it = math.nan, 0, first - 1
    m = mix.shape[0]
    for it in range(first, last + 1):
        k = it - first
        Y = _moved(X, L, t)
        d, j = _nearest(Y, ix, k)
        cnt, kept_it, rmse_it, A, b, c, _ = aniso_pass._kernel(
            Y, d, j, Q, N, E, False, trim, min_sigma, offset
        )
        if cnt < 10:
            break
        reached, kept, rmse = reached + 1, kept_it, rmse_it
        if kept_it.shape[0] < 10:
            break
        PT = np.ascontiguousarray(P.T)
        ok, delta = _solve(PT @ A @ P, PT @ b)
        if not ok:
            break
        R_w = _rotation(delta[:3])
        ds = np.zeros(6)
        for q in range(m):
            for e in range(6):
                ds[e] += delta[6 + q] * mix[q, e]
        M = np.eye(3) + _strain(ds, E)
        L = _mul(_mul(M, R_w), L)
        t = c + _mv(M, _mv(R_w, t - c)) + delta[3:6]
        if use_offset:
            offset += delta[-1]
        settled = (
            np.sqrt(np.sum(delta[:3] ** 2)) < 1e-6
            and np.sqrt(np.sum(delta[3:6] ** 2)) < 1e-5
            and np.all(np.abs(delta[6:]) < 1e-6)
        )
        if settled and ix[9][k + 1] <= final:
            break
    return L, t, offset, it, reached, kept, rmse


if available:
    import numba

    _rotation = numba.njit(nogil=True, cache=True, inline="always")(_rotation)
    _mul = numba.njit(nogil=True, cache=True, inline="always")(_mul)
    _mv = numba.njit(nogil=True, cache=True, inline="always")(_mv)
    _moved = numba.njit(nogil=True, cache=True)(_moved)
    _nearest = numba.njit(nogil=True, cache=True)(_nearest)
    _solve = numba.njit(nogil=True, cache=True)(_solve)
    _strain = numba.njit(nogil=True, cache=True)(_strain)
    similarity = numba.njit(nogil=True, cache=True)(similarity)
    anisotropic = numba.njit(nogil=True, cache=True)(anisotropic)


def bounds_from(dist_mm: float, *, final_mm: float, count: int) -> list[float]:
    """The fits' match bounds from ``dist_mm`` on, ``count`` of them: each 0.7 of the last,
    down to ``final_mm`` (the callers' own sequence, the same floats)."""
    out = [dist_mm]
    for _ in range(count - 1):
        out.append(max(final_mm, out[-1] * 0.7))
    return out


def pack(index: nearest.CellIndex, bounds: list[float]) -> tuple[Any, ...]:
    """The index and each iteration's cell offsets for ``_nearest``: iteration k's bound
    ``bounds[k]`` (one more bound than iterations: the settled test's)."""
    parts = [index._offsets_for(float(b)) for b in bounds]
    seg = np.zeros(len(parts) + 1, np.int64)
    seg[1:] = np.cumsum([len(o) for o, _ in parts])
    offsets = np.ascontiguousarray(np.concatenate([o for o, _ in parts]), dtype=np.int64)
    lb2 = np.ascontiguousarray(np.concatenate([w for _, w in parts]), dtype=np.float64)
    return (
        index._by_cell, index.order, index.starts, index.origin, index.dims,
        float(index.cell_mm), offsets, lb2, seg, np.asarray(bounds, np.float64),
        bool(index.columns),
    )  # fmt: skip


def warm_up() -> float:
    """Compile (or load) the loops, with the callers' argument types; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        rng = np.random.default_rng(0)
        Q = rng.normal(size=(30, 3))
        N = np.tile([0.0, 0.0, 1.0], (30, 1))
        X = Q + 0.01
        ix = pack(nearest.CellIndex(Q, 0.5, columns=True), [1.0, 0.8])
        cols = np.arange(6, dtype=np.int64)
        similarity(X, Q, N, ix, np.eye(3), np.zeros(3), 1.0, 0.0, cols, 2, 2, 0.08, 3.0, 0.002)
        P = np.ascontiguousarray(np.eye(13)[:, :6])
        anisotropic(
            X, Q, N, np.eye(3), ix, np.eye(3), np.zeros(3), 0.0, P, np.zeros((0, 6)), False, 2, 2,
            0.08, 3.0, 0.002,
        )  # fmt: skip
    return time.perf_counter() - t0
