"""How far each point's surface normal leaves the scanner's axis, for ICP's steepness filter
(issue 11 point 3): the current cloud's normals serve only that filter (point-to-plane ICP
uses the reference's), and Open3D's ``estimate_normals`` with its k-d tree was a third of
the ICP stage in the steady state (~14 ms of ~42 on the full preset's fly, 5 700 points).

The segmented clouds come off the A-scan grid: one point per (x, y) node, so the grid is
their spatial index. ``incidence_cos`` finds each point's neighbours as Open3D's hybrid
search does (the ``max_nn`` nearest in 3D within ``radius_mm``), walking the grid's offsets
by planar distance, which bounds the 3D one from below, and takes |n_z| of the smallest
eigenvector of their covariance in closed form: one numba pass, ~1 ms. A cloud off a grid
(or numba missing) gets None, and the caller Open3D's normals (``IcpParams.source_normals``
picks the oracle: ``tests/estimation/test_icp_steady.py`` compares the kept points and the poses).
"""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit
from server.estimation.fast.surface import _shared
from server.estimation.lattice import grid_nodes
from server.estimation.threads import default_workers, shared_pool

_MIN_PARALLEL = 2000
"""Points below which one thread does it (a thread's start costs more)."""

FloatArray = npt.NDArray[np.float64]

_last_lock = threading.Lock()
_last: tuple[FloatArray, float, int, FloatArray | None] | None = None
"""The last call's cloud, radius, ``max_nn`` and answer: the verify check asks again for the
very cloud ICP's source was made of (``verify._counted``, ``icp.SourceClouds.of``; 3-4 ms on
the full preset's fly, issue 27)."""


def incidence_cos(
    points_mm: FloatArray,
    *,
    radius_mm: float,
    max_nn: int,
    workers: int | None = None,
    at: npt.NDArray[np.intp] | None = None,
) -> FloatArray | None:
    """|cos| of the angle between each point's normal (its ``max_nn`` nearest neighbours
    within ``radius_mm``, itself included, as Open3D's ``KDTreeSearchParamHybrid``) and the z
    axis; 1 where fewer than three neighbours leave it undefined (Open3D's default normal).
    None where the points are not one per node of a regular (x, y) grid, or without numba.
    ``workers``: threads (default: the surface stage's). ``at``: only these points' (their
    neighbours still all the cloud's: the same values as the whole answer's there). The same
    cloud asked again (equal to the last whole call's) gets that answer again (a copy)."""
    global _last
    P = np.ascontiguousarray(points_mm, dtype=np.float64)
    kept = _kept(P, radius_mm, max_nn)
    if kept is not None:
        whole = kept[0]
        return None if whole is None else (whole.copy() if at is None else whole[at])
    out = _incidence_cos(P, radius_mm=radius_mm, max_nn=max_nn, workers=workers, at=at)
    if at is None:
        with _last_lock:
            _last = (P.copy(), radius_mm, max_nn, None if out is None else out.copy())
    return out


def _kept(P: FloatArray, radius_mm: float, max_nn: int) -> tuple[FloatArray | None] | None:
    """The last whole answer (in a tuple: it may be None) where ``P`` and the settings are
    the last call's; None otherwise."""
    with _last_lock:
        last = _last
    if last is None or last[1] != radius_mm or last[2] != max_nn or last[0].shape != P.shape:
        return None
    return (last[3],) if np.array_equal(last[0], P) else None


def _incidence_cos(
    P: FloatArray,
    *,
    radius_mm: float,
    max_nn: int,
    workers: int | None,
    at: npt.NDArray[np.intp] | None,
) -> FloatArray | None:
    """``incidence_cos`` computed."""
    workers = default_workers() if workers is None else workers
    if not available or len(P) < 3 or max_nn < 1:
        return None
    grid = grid_nodes(P)
    if grid is None:
        return None
    node, i, j, dx, dy = grid
    ri, rj = int(radius_mm / dx) + 1, int(radius_mm / dy) + 1
    di, dj = np.mgrid[-ri : ri + 1, -rj : rj + 1]
    d2 = (di * dx) ** 2 + (dj * dy) ** 2
    order = np.argsort(d2, axis=None, kind="stable")
    within = d2.ravel()[order] <= radius_mm**2 * (1.0 + 1e-9)
    order = order[within]
    sel = np.arange(len(P), dtype=np.int64) if at is None else np.asarray(at, np.int64)
    out = np.empty(len(sel))
    # The node image bordered by the offsets' reach (no node there): each neighbour one
    # lookup at the point's flat index plus the offset's, never a bounds test.
    nx, ny = node.shape
    padded = np.full((nx + 2 * ri, ny + 2 * rj), -1, np.int64)
    padded[ri : ri + nx, rj : rj + ny] = node
    width = ny + 2 * rj
    args = (
        P,
        (i.astype(np.int64) + ri) * width + (j.astype(np.int64) + rj),
        padded.ravel(),
        (di.ravel()[order] * width + dj.ravel()[order]).astype(np.int64),
        d2.ravel()[order].astype(np.float64),
        radius_mm**2,
    )

    def part(lo: int, hi: int) -> None:
        _incidence(*args, np.empty(max_nn), np.empty(max_nn, np.int64), sel, out, lo, hi)

    if workers <= 1 or len(sel) < _MIN_PARALLEL:
        part(0, len(sel))
    else:  # nogil: the parts run side by side, the caller's thread and the surface stage's pool
        # A few parts per thread: where another process holds a core, the free thread takes
        # the parts left instead of waiting for its half (each point's answer is its own).
        # The caller takes parts too (``surface._shared``) instead of waiting for the pool's
        # threads: none to wake where they are busy (a reference made on another thread) or
        # slow to get a core. No wall gain measured on the bench's fly otherwise (5.6 -> 5.3
        # and 5.4 -> 5.8 ms, load 3-7): it is for the busy pool.
        n_parts = min(4 * workers, len(sel) // (_MIN_PARALLEL // 4))
        bounds = np.linspace(0, len(sel), n_parts + 1).astype(int)
        slices = [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        _shared(slices, part, workers, shared_pool(workers))
    return out


def _incidence(
    P: FloatArray,
    at_node: npt.NDArray[np.int64],
    node: npt.NDArray[np.int64],
    off: npt.NDArray[np.int64],
    off_d2: FloatArray,
    r2: float,
    best_d2: FloatArray,
    best_q: npt.NDArray[np.int64],
    sel: npt.NDArray[np.int64],
    out: FloatArray,
    lo: int,
    hi: int,
) -> None:
    """``out[t]`` for the points ``sel[t]``, t in ``lo`` .. ``hi`` - 1: ``node`` the bordered
    image of point indices (flat; -1: none), ``at_node`` each point's flat index in it,
    ``off`` the offsets' (by planar distance, squared ``off_d2``)."""
    k_max = len(best_d2)
    n_off = len(off_d2)
    for t in range(lo, hi):
        p = sel[t]
        x, y, z = P[p, 0], P[p, 1], P[p, 2]
        at = at_node[p]
        cnt = 0
        worst = r2  # the k-th nearest's squared distance once there are k, else the radius's
        for o in range(n_off):
            # The planar distance bounds the 3D one from below: past the k-th, nothing nearer.
            if off_d2[o] > worst * (1.0 + 1e-9):
                break
            q = node[at + off[o]]
            if q < 0:
                continue
            ex, ey, ez = P[q, 0] - x, P[q, 1] - y, P[q, 2] - z
            dq = ex * ex + ey * ey + ez * ez
            if dq > r2 or (cnt == k_max and dq >= worst):
                continue
            k = cnt if cnt < k_max else k_max - 1
            while k > 0 and best_d2[k - 1] > dq:  # insertion into the sorted k nearest
                best_d2[k] = best_d2[k - 1]
                best_q[k] = best_q[k - 1]
                k -= 1
            best_d2[k] = dq
            best_q[k] = q
            if cnt < k_max:
                cnt += 1
            if cnt == k_max:
                worst = best_d2[k_max - 1]
        out[t] = _cos_z(P, best_q, cnt)


def _cos_z(P: FloatArray, idx: npt.NDArray[np.int64], cnt: int) -> float:
    """|z| of the unit eigenvector of the smallest eigenvalue of the covariance of
    ``P[idx[:cnt]]`` (closed form: the trigonometric eigenvalue, then the longest cross
    product of two rows of C - λI); 1 below three points (Open3D's (0, 0, 1) there) or where
    it is undefined."""
    if cnt < 3:
        return 1.0
    mx = my = mz = 0.0
    for k in range(cnt):
        q = idx[k]
        mx += P[q, 0]
        my += P[q, 1]
        mz += P[q, 2]
    mx /= cnt
    my /= cnt
    mz /= cnt
    a = b = c = d = e = f = 0.0  # xx, yy, zz, xy, xz, yz
    for k in range(cnt):
        q = idx[k]
        ux, uy, uz = P[q, 0] - mx, P[q, 1] - my, P[q, 2] - mz
        a += ux * ux
        b += uy * uy
        c += uz * uz
        d += ux * uy
        e += ux * uz
        f += uy * uz
    scale = max(a, b, c, abs(d), abs(e), abs(f))
    if scale <= 0.0:
        return 1.0
    a, b, c, d, e, f = a / scale, b / scale, c / scale, d / scale, e / scale, f / scale
    q3 = (a + b + c) / 3.0
    p1 = d * d + e * e + f * f
    p2 = (a - q3) ** 2 + (b - q3) ** 2 + (c - q3) ** 2 + 2.0 * p1
    if p2 <= 1e-30:
        return 1.0  # isotropic: no direction stands out
    pp = math.sqrt(p2 / 6.0)
    # det((C - q I) / p) / 2, the cosine of three times the eigenvalues' angle
    ba, bb, bc = (a - q3) / pp, (b - q3) / pp, (c - q3) / pp
    bd, be, bf = d / pp, e / pp, f / pp
    r = 0.5 * (ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be))
    r = min(1.0, max(-1.0, r))
    lam = q3 + 2.0 * pp * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)  # the smallest
    r0 = (a - lam, d, e)
    r1 = (d, b - lam, f)
    r2 = (e, f, c - lam)
    best_n = 0.0
    nz = 1.0
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):
        cx = u[1] * v[2] - u[2] * v[1]
        cy = u[2] * v[0] - u[0] * v[2]
        cz = u[0] * v[1] - u[1] * v[0]
        n2 = cx * cx + cy * cy + cz * cz
        if n2 > best_n:
            best_n = n2
            nz = abs(cz) / math.sqrt(n2)
    return nz if best_n > 0.0 else 1.0


if available:
    _cos_z = jit(_cos_z, inline=True)
    _incidence = jit(_incidence)


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    grid = np.array([[x, y, 0.01 * x] for x in range(3) for y in range(3)], np.float64)
    incidence_cos(grid, radius_mm=2.0, max_nn=5)
    return time.perf_counter() - t0
