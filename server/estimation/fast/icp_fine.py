"""The finest ICP scale without Open3D's per-call set-up (issue 11 point 3): Open3D's
``registration_icp`` (point to plane, Tukey kernel) run as a numba kernel onto a reference
cloud that lies on the A-scan grid.

Why: in the steady state the finest scale was the largest share of the ICP stage (16-28 ms
of ~40 on the full preset's fly). Each Open3D call builds a KD-tree of the target (the
reference: ~5 500 points) again, and each correspondence is a hybrid search that gathers
*every* target point within the correspondence distance (0.08 mm: ~50 points on a 20 µm
grid), sorts them and keeps the nearest. The reference comes off the A-scan grid (one point
per (x, y) node), so the grid is its spatial index, built once (``LatticeTarget.of``): the
nearest point is found by walking the nodes around the query in order of the least planar
distance they can have from it (a lower bound of the 3D one), stopping once that bound
passes the nearest found.

Same algorithm as Open3D's (``pipelines/registration/Registration.cpp``, 0.19-0.20): the
source moved by the start; its correspondences (the nearest target point, kept if its
squared distance is below the distance's square); then per iteration the point-to-plane
Gauss-Newton step with Tukey weights ``(1 - min(1, |r| / k)^2)^2`` (J = [p x n, n]; the 6x6
system refused where |det| < 1e-6, as ``SolveLinearSystemPSD``), the update composed as
Rz·Ry·Rx of its angles, the source moved by it, the correspondences again, and the stop once
the fitness and the residual both change by less than the criteria. Not bit-identical:
Open3D sums the normal equations over its OpenMP threads in the order they finish (so it
is not even reproducible itself), and it solves by LDLT where this solves by LU; the poses
agree to rounding (``tests/estimation/test_icp_fine.py``), and Open3D stays the path for
``IcpParams(fast=False)`` and for a reference off a grid.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit, jit_nrt
from server.estimation.lattice import grid_nodes

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclasses.dataclass(frozen=True)
class LatticeTarget:
    """A target cloud (points, unit normals) indexed by the (x, y) grid it lies on."""

    points: FloatArray
    normals: FloatArray
    node: IntArray
    """(nx, ny): the point on each grid node, -1: none."""
    origin: tuple[float, float]
    step: tuple[float, float]

    @staticmethod
    def of(points_mm: npt.ArrayLike, normals: npt.ArrayLike) -> LatticeTarget | None:
        """The index of a cloud with one point per node of a regular (x, y) grid; None where
        it is off one (or numba is missing): the caller keeps Open3D then."""
        P = np.ascontiguousarray(points_mm, dtype=np.float64)
        if not available or P.ndim != 2 or len(P) < 3:
            return None
        grid = grid_nodes(P)
        if grid is None:
            return None
        node, i, j, dx, dy = grid
        origin = (float(P[i == 0, 0][0]), float(P[j == 0, 1][0]))
        return LatticeTarget(
            P, np.ascontiguousarray(normals, dtype=np.float64), node, origin, (dx, dy)
        )

    def offsets(self, dist_mm: float) -> tuple[IntArray, IntArray, FloatArray]:
        """The node offsets a query can find a point within ``dist_mm`` at, by the least
        squared planar distance a point there can have from it (the query's nearest node is
        at most half a step away in each axis; a little less, for the points' 1e-6 step off
        their lattice), ascending."""
        dx, dy = self.step
        ri, rj = math.ceil(dist_mm / dx + 0.5), math.ceil(dist_mm / dy + 0.5)
        di, dj = np.mgrid[-ri : ri + 1, -rj : rj + 1]
        slack = 0.5 + 1e-5
        lb2 = (np.maximum(np.abs(di) - slack, 0.0) * dx) ** 2
        lb2 = lb2 + (np.maximum(np.abs(dj) - slack, 0.0) * dy) ** 2
        order = np.argsort(lb2, axis=None, kind="stable")
        keep = lb2.ravel()[order] < dist_mm**2
        order = order[keep]
        return (
            di.ravel()[order].astype(np.int64),
            dj.ravel()[order].astype(np.int64),
            lb2.ravel()[order].astype(np.float64),
        )

    def register(
        self,
        source_mm: npt.ArrayLike,
        T_init: FloatArray,
        *,
        dist_mm: float,
        iterations: int,
        tukey_k: float,
        k_sigmas: float = 0.0,
        k_floor: float = 0.0,
        k_stride: int = 1,
        relative_fitness: float = 1e-9,
        relative_rmse: float = 1e-9,
    ) -> tuple[FloatArray, float, float, float]:
        """Open3D's ``registration_icp`` of ``source_mm`` onto this target from ``T_init``:
        (transformation, fitness, inlier rmse, Tukey's k). ``k_sigmas`` > 0: k is that many
        robust sigmas (1.4826 x the median |point-to-plane residual|) of the matches at the
        start, of every ``k_stride``-th source point, within ``k_floor`` and ``tukey_k``
        (``tukey_k`` where fewer than 16 of them match): read off the first matching, which
        the loop makes anyway."""
        X = np.ascontiguousarray(source_mm, dtype=np.float64)
        T = np.ascontiguousarray(T_init, dtype=np.float64).copy()
        off_i, off_j, off_lb2 = self.offsets(dist_mm)
        stats = np.array([0.0, 0.0, float(k_sigmas), float(k_floor), float(max(1, k_stride))])
        _register(
            X.copy(),  # moved in place, iteration after iteration, as Open3D's copy
            self.points,
            self.normals,
            self.node,
            float(self.origin[0]),
            float(self.origin[1]),
            float(self.step[0]),
            float(self.step[1]),
            off_i,
            off_j,
            off_lb2,
            float(dist_mm) ** 2,
            int(iterations),
            float(tukey_k),
            float(relative_fitness),
            float(relative_rmse),
            T,
            np.empty(len(X), np.int64),
            stats,
        )
        return T, float(stats[0]), float(stats[1]), float(stats[2])


def _transform(X: FloatArray, T: FloatArray) -> None:
    """X <- T·X in place (Open3D's ``TransformPoints``: each row's products summed left to
    right, the translation last)."""
    for p in range(X.shape[0]):
        x, y, z = X[p, 0], X[p, 1], X[p, 2]
        for r in range(3):
            X[p, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]


def _match(
    X: FloatArray,
    Q: FloatArray,
    node: IntArray,
    x0: float,
    y0: float,
    dx: float,
    dy: float,
    off_i: IntArray,
    off_j: IntArray,
    off_lb2: FloatArray,
    r2: float,
    corr: IntArray,
) -> tuple[int, float]:
    """Each source point's nearest target point with a squared distance below ``r2``
    (``corr``: its index, -1: none); the count matched and their squared distances' sum."""
    nx, ny = node.shape
    n_off = off_lb2.shape[0]
    count = 0
    error2 = 0.0
    for p in range(X.shape[0]):
        px, py, pz = X[p, 0], X[p, 1], X[p, 2]
        corr[p] = -1
        u = (px - x0) / dx
        v = (py - y0) / dy
        if not (abs(u) < 1e9 and abs(v) < 1e9):
            continue  # far off the grid, or not finite
        i0 = math.floor(u + 0.5)
        j0 = math.floor(v + 0.5)
        best = r2
        bq = -1
        for o in range(n_off):
            if off_lb2[o] >= best:
                break  # no node further on can hold a point nearer than the nearest found
            a = i0 + off_i[o]
            b = j0 + off_j[o]
            if a < 0 or b < 0 or a >= nx or b >= ny:
                continue
            q = node[a, b]
            if q < 0:
                continue
            e0 = px - Q[q, 0]
            e1 = py - Q[q, 1]
            e2 = pz - Q[q, 2]
            d2 = e0 * e0 + e1 * e1 + e2 * e2
            if d2 < best:
                best = d2
                bq = q
        if bq >= 0:
            corr[p] = bq
            count += 1
            error2 += best
    return count, error2


def _step(X: FloatArray, Q: FloatArray, N: FloatArray, corr: IntArray, k: float) -> Any:
    """The point-to-plane Gauss-Newton update (4x4) from the correspondences, Tukey-weighted;
    the identity where none, or where the system is singular (|det| < 1e-6)."""
    A = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    found = False
    for p in range(X.shape[0]):
        q = corr[p]
        if q < 0:
            continue
        found = True
        sx, sy, sz = X[p, 0], X[p, 1], X[p, 2]
        nx, ny, nz = N[q, 0], N[q, 1], N[q, 2]
        r = (sx - Q[q, 0]) * nx + (sy - Q[q, 1]) * ny + (sz - Q[q, 2]) * nz
        e = min(1.0, abs(r) / k)
        w = (1.0 - e * e) ** 2
        J[0] = sy * nz - sz * ny
        J[1] = sz * nx - sx * nz
        J[2] = sx * ny - sy * nx
        J[3] = nx
        J[4] = ny
        J[5] = nz
        for a in range(6):
            ja = J[a] * w
            for b in range(6):
                A[a, b] += ja * J[b]
            g[a] += ja * r
    T = np.eye(4)
    if not found:
        return T
    det = np.linalg.det(A)
    if not (abs(det) >= 1e-6) or math.isinf(det):
        return T
    x = np.linalg.solve(A, -g)
    ca, sa = math.cos(x[0]), math.sin(x[0])  # Rz(x2) · Ry(x1) · Rx(x0)
    cb, sb = math.cos(x[1]), math.sin(x[1])
    cc, sc = math.cos(x[2]), math.sin(x[2])
    T[0, 0] = cc * cb
    T[0, 1] = cc * sb * sa - sc * ca
    T[0, 2] = cc * sb * ca + sc * sa
    T[1, 0] = sc * cb
    T[1, 1] = sc * sb * sa + cc * ca
    T[1, 2] = sc * sb * ca - cc * sa
    T[2, 0] = -sb
    T[2, 1] = cb * sa
    T[2, 2] = cb * ca
    T[0, 3] = x[3]
    T[1, 3] = x[4]
    T[2, 3] = x[5]
    return T


def _sigma_k(
    X: FloatArray,
    Q: FloatArray,
    N: FloatArray,
    corr: IntArray,
    stride: int,
    sigmas: float,
    floor: float,
    cap: float,
) -> float:
    """Tukey's k from the matches' spread: ``sigmas`` x 1.4826 x the median |residual| of
    every ``stride``-th point's match, within [floor, cap]; ``cap`` for fewer than 16."""
    r = np.empty((X.shape[0] + stride - 1) // stride)
    m = 0
    for p in range(0, X.shape[0], stride):
        q = corr[p]
        if q >= 0:
            e = (X[p, 0] - Q[q, 0]) * N[q, 0] + (X[p, 1] - Q[q, 1]) * N[q, 1]
            r[m] = abs(e + (X[p, 2] - Q[q, 2]) * N[q, 2])
            m += 1
    if m < 16:
        return cap
    return min(cap, max(floor, sigmas * 1.4826 * np.median(r[:m])))


def _register(
    X: FloatArray,
    Q: FloatArray,
    N: FloatArray,
    node: IntArray,
    x0: float,
    y0: float,
    dx: float,
    dy: float,
    off_i: IntArray,
    off_j: IntArray,
    off_lb2: FloatArray,
    r2: float,
    iterations: int,
    k: float,
    rel_fitness: float,
    rel_rmse: float,
    T: FloatArray,
    corr: IntArray,
    stats: FloatArray,
) -> None:
    """``RegistrationICP``'s loop; ``T`` (the start) becomes the result, ``stats`` its
    (fitness, inlier rmse, k) from (-, -, k's sigmas, floor, stride: ``register``)."""
    n = X.shape[0]
    _transform(X, T)
    count, error2 = _match(X, Q, node, x0, y0, dx, dy, off_i, off_j, off_lb2, r2, corr)
    if stats[2] > 0.0:
        k = _sigma_k(X, Q, N, corr, int(stats[4]), stats[2], stats[3], k)
    fitness = count / n if count > 0 else 0.0
    rmse = math.sqrt(error2 / count) if count > 0 else 0.0
    for _ in range(iterations):
        U = _step(X, Q, N, corr, k)
        T[:, :] = U @ T
        _transform(X, U)
        count, error2 = _match(X, Q, node, x0, y0, dx, dy, off_i, off_j, off_lb2, r2, corr)
        f_new = count / n if count > 0 else 0.0
        r_new = math.sqrt(error2 / count) if count > 0 else 0.0
        settled = abs(fitness - f_new) < rel_fitness and abs(rmse - r_new) < rel_rmse
        fitness, rmse = f_new, r_new
        if settled:
            break
    stats[0] = fitness
    stats[1] = rmse
    stats[2] = k


if available:
    _transform = jit(_transform)
    _match = jit(_match)
    _step = jit_nrt(_step)
    _sigma_k = jit_nrt(_sigma_k)
    _register = jit_nrt(_register)


def warm_up() -> float:
    """Compile (or load) the kernels; seconds (0.0 without numba)."""
    import time

    t0 = time.perf_counter()
    if available:
        grid = np.array([[x, y, 0.01 * x] for x in range(4) for y in range(4)], np.float64)
        normals = np.tile([0.0, 0.0, 1.0], (len(grid), 1))
        target = LatticeTarget.of(grid, normals)
        if target is not None:
            target.register(grid + 0.01, np.eye(4), dist_mm=1.5, iterations=2, tukey_k=0.5)
    return time.perf_counter() - t0
