"""The platform plane's grid work as numba kernels (issue 11 point 3): the height of every
pixel above a plane, the points of a band around it (regularly subsampled), and the trimmed
total-least-squares fit's sums, each in one or two passes without full-grid temporaries.

The plain versions (numpy) are in ``platform_plane``;
``tests/estimation/test_surface_fast.py`` holds the heights bit for bit and the band's
points equal, and the refined plane within 1e-12.
Caching as ``surface_fast``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

BoolArray = npt.NDArray[np.bool_]


def _plane_height(depth: Any, hx: Any, hy: Any, p2: float, n2: float, out: Any) -> None:
    """``platform_plane.DepthGrid.height``: (depth - p2) * n2 + (hx[i] + hy[j]), the same IEEE
    operations in the same order (float64; no fused multiply-add), in one pass."""
    nx, ny = out.shape
    for i in range(nx):
        d = depth[i]
        o = out[i]
        x = hx[i]
        for j in range(ny):
            o[j] = (np.float64(d[j]) - p2) * n2 + (x + hy[j])


def _band_height(depth: Any, hx: Any, hy: Any, p2: float, n2: float, i: int, j: int) -> Any:
    """``_plane_height``'s value at (i, j), the same operations."""
    return (np.float64(depth[i, j]) - p2) * n2 + (hx[i] + hy[j])


def _band_count(depth: Any, mask: Any, hx: Any, hy: Any, p2: float, n2: float, half: float) -> int:
    """Pixels of ``mask`` whose height above the plane is within ``half`` either side."""
    n = 0
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):  # branch-free: the loop vectorises
            n += mask[i, j] & (abs(_band_height(depth, hx, hy, p2, n2, i, j)) <= half)
    return n


def _band_points(
    depth: Any,
    mask: Any,
    hx: Any,
    hy: Any,
    p2: float,
    n2: float,
    half: float,
    step: int,
    x: Any,
    y: Any,
    out: Any,
) -> int:
    """Every ``step``-th of those pixels in row-major order as (x, y, depth) into ``out``;
    how many."""
    left = 0  # pixels to pass before the next one taken (a countdown: no division)
    m = 0
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            if mask[i, j] & (abs(_band_height(depth, hx, hy, p2, n2, i, j)) <= half):
                if left == 0:
                    out[m, 0] = x[i]
                    out[m, 1] = y[j]
                    out[m, 2] = depth[i, j]
                    m += 1
                    left = step
                left -= 1
    return m


def _point_height(P: Any, k: int, p: Any, nrm: Any) -> Any:
    """Point k's signed height above the plane (``p``, ``nrm``)."""
    return (P[k, 0] - p[0]) * nrm[0] + (P[k, 1] - p[1]) * nrm[1] + (P[k, 2] - p[2]) * nrm[2]


def _plane_fit(P: Any, p: Any, nrm: Any, band: float, c: Any, cov: Any) -> int:
    """The points within ``band`` of the plane: their centroid into ``c`` and their centred
    scatter matrix into ``cov`` (two passes: no raw moments to cancel); how many."""
    count = 0
    s0 = s1 = s2 = 0.0
    for k in range(P.shape[0]):
        if abs(_point_height(P, k, p, nrm)) <= band:
            count += 1
            s0 += P[k, 0]
            s1 += P[k, 1]
            s2 += P[k, 2]
    for a in range(3):
        for b in range(3):
            cov[a, b] = 0.0
    if count == 0:
        return 0
    c[0] = s0 / count
    c[1] = s1 / count
    c[2] = s2 / count
    for k in range(P.shape[0]):
        if abs(_point_height(P, k, p, nrm)) <= band:
            q0 = P[k, 0] - c[0]
            q1 = P[k, 1] - c[1]
            q2 = P[k, 2] - c[2]
            cov[0, 0] += q0 * q0
            cov[0, 1] += q0 * q1
            cov[0, 2] += q0 * q2
            cov[1, 1] += q1 * q1
            cov[1, 2] += q1 * q2
            cov[2, 2] += q2 * q2
    cov[1, 0] = cov[0, 1]
    cov[2, 0] = cov[0, 2]
    cov[2, 1] = cov[1, 2]
    return count


def _abs_heights(P: Any, p: Any, nrm: Any, band: float, p_new: Any, n_new: Any, out: Any) -> int:
    """|height| above the new plane of the points within ``band`` of the old one, into
    ``out``; how many."""
    m = 0
    for k in range(P.shape[0]):
        if abs(_point_height(P, k, p, nrm)) <= band:
            out[m] = abs(_point_height(P, k, p_new, n_new))
            m += 1
    return m


def _inlier_counts(x: Any, y: Any, z: Any, nrm: Any, offset: Any, tol: float, out: Any) -> None:
    """Per hypothesis h, the points (columns ``x``, ``y``, ``z``) within ``tol`` of the plane
    ``P · nrm[h] = offset[h]`` (``interfaces.dominant_plane``'s RANSAC count, without its
    (n, h) matrix of heights). The columns apart, each contiguous: the loop vectorises with
    whole loads (the (n, 3) rows' strided ones took 7x longer: 0.12 ms for 3 000 points and
    48 hypotheses, now ~0.02); each lane the same IEEE operations in the same order, so the
    same counts."""
    for h in range(nrm.shape[0]):
        a, b, c, d = nrm[h, 0], nrm[h, 1], nrm[h, 2], offset[h]
        count = 0
        for k in range(x.shape[0]):  # branch-free: the loop vectorises
            count += abs(x[k] * a + y[k] * b + z[k] * c - d) <= tol
        out[h] = count


if available:
    _inlier_counts = jit(_inlier_counts)
    _plane_height = jit(_plane_height)
    _band_height = jit(_band_height, inline=True)
    _point_height = jit(_point_height, inline=True)
    _band_count = jit(_band_count)
    _band_points = jit(_band_points)
    _plane_fit = jit(_plane_fit)
    _abs_heights = jit(_abs_heights)


def plane_height(
    depth: npt.NDArray[np.floating],
    hx: npt.NDArray[np.float64],
    hy: npt.NDArray[np.float64],
    p2: float,
    n2: float,
) -> npt.NDArray[np.float64]:
    """(nx, ny) height above a plane: (depth - p2) * n2 + (hx[i] + hy[j])."""
    out = np.empty(depth.shape, np.float64)
    _plane_height(np.ascontiguousarray(depth), hx, hy, float(p2), float(n2), out)
    return out


def band_points(
    depth: npt.NDArray[np.floating],
    mask: BoolArray,
    hx: npt.NDArray[np.float64],
    hy: npt.NDArray[np.float64],
    p2: float,
    n2: float,
    *,
    half_mm: float,
    max_points: int,
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """(m, 3) points of ``mask`` within ``half_mm`` of the plane (``plane_height``'s terms),
    every k-th in row-major order so that at most ``max_points`` remain (``DepthGrid.sample``'s
    subsample): two passes over the grid, no full-grid temporaries."""
    d = np.ascontiguousarray(depth)
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    n = _band_count(d, m, hx, hy, float(p2), float(n2), float(half_mm))
    step = n // max_points + 1 if n > max_points else 1
    out = np.empty((-(-n // step), 3), np.float64)
    got = _band_points(d, m, hx, hy, float(p2), float(n2), float(half_mm), step, x, y, out)
    return out[:got]


def trimmed_plane(
    points: npt.NDArray[np.float64],
    point_mm: npt.NDArray[np.float64],
    normal: npt.NDArray[np.float64],
    band_mm: float,
) -> tuple[int, npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The points within ``band_mm`` of the plane: how many, their centroid, their centred
    scatter matrix (3, 3)."""
    c = np.empty(3)
    cov = np.empty((3, 3))
    n = _plane_fit(np.ascontiguousarray(points), point_mm, normal, float(band_mm), c, cov)
    return n, c, cov


def abs_heights(
    points: npt.NDArray[np.float64],
    point_mm: npt.NDArray[np.float64],
    normal: npt.NDArray[np.float64],
    band_mm: float,
    new_point_mm: npt.NDArray[np.float64],
    new_normal: npt.NDArray[np.float64],
    count: int,
) -> npt.NDArray[np.float64]:
    """|height| above the new plane of the ``count`` points within ``band_mm`` of the old."""
    out = np.empty(count)
    got = _abs_heights(
        np.ascontiguousarray(points),
        point_mm,
        normal,
        float(band_mm),
        new_point_mm,
        new_normal,
        out,
    )
    return out[:got]


def inlier_counts(
    points: npt.NDArray[np.float64],
    normals: npt.NDArray[np.float64],
    offsets: npt.NDArray[np.float64],
    tol_mm: float,
) -> npt.NDArray[np.int64]:
    """(h,) for each plane ``x · normals[h] = offsets[h]``, the ``points`` within ``tol_mm``."""
    out = np.empty(len(normals), np.int64)
    cols = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)  # (3, n)
    _inlier_counts(
        cols[0],
        cols[1],
        cols[2],
        np.ascontiguousarray(normals, dtype=np.float64),
        np.ascontiguousarray(offsets, dtype=np.float64),
        float(tol_mm),
        out,
    )
    return out


def warm_up() -> float:
    """Compile (or load) the kernels for float32 depth maps; seconds."""
    t0 = time.perf_counter()
    if available:
        z = np.zeros(3)
        up = np.array([0.0, 0.0, 1.0])
        plane_height(np.zeros((3, 3), np.float32), z, z, 0.0, 1.0)
        P = band_points(
            np.zeros((3, 3), np.float32), np.ones((3, 3), np.bool_), z, z, 0.0, 1.0,
            half_mm=1.0, max_points=4, x=z, y=z,
        )  # fmt: skip
        n, c, _ = trimmed_plane(P, z, up, 1.0)
        abs_heights(P, z, up, 1.0, c, up, n)
        inlier_counts(P, up[None], z[:1], 1.0)
    return time.perf_counter() - t0
