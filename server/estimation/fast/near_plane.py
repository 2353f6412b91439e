"""The A-scans whose first return lies within a band of a plane, in one pass over the grid
(issue 27): ``interfaces.near_plane``'s plain form builds the plane's depth map, its distance
map, a mask and then its indices (four full-grid passes and temporaries, ~0.4 ms on the full
grid); this kernel decides each A-scan by the plane's depth computed with the same IEEE
operations in the same order (no fused multiply-add) wherever a cheaper product leaves it in
doubt, and keeps its index: the same indices (``tests/estimation/test_speed_oracles.py``,
``test_segment_stage_fast.py`` with depths on the band's edges). Caching as
``surface_fast``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

#: Within this of the band's edge by the product, the quotient decides (mm: the product and
#: the quotient of depths of a few mm differ by ~1e-15).
_SURE_MM = 1e-9


def _near(
    depth: Any,
    k: Any,
    x: Any,
    y: Any,
    p: Any,
    n: Any,
    half: float,
    min_k: int,
    ty: Any,
    out: Any,
) -> int:
    """Flat indices (row-major) of the A-scans with k >= ``min_k`` and |depth - plane| <=
    ``half`` into ``out``; how many. The plane's depth by a product with 1/n_z first, within a few
    ulp of the quotient: only an A-scan that lies within ``_SURE_MM`` of the band's edge by
    it is decided again by the quotient itself (the division per A-scan was most of the
    kernel's time: 0.20 -> 0.14 ms on the full grid); the y term once per column into ``ty``
    (the same product as the per-A-scan expression's: the same bits)."""
    nx, ny = depth.shape
    for j in range(ny):
        ty[j] = n[1] * (y[j] - p[1])
    inv = 1.0 / n[2]
    m = 0
    for i in range(nx):
        dx = n[0] * (x[i] - p[0])
        for j in range(ny):
            if k[i, j] >= min_k:
                t = dx + ty[j]
                e = abs(depth[i, j] - (p[2] - t * inv)) - half
                if not e <= _SURE_MM:  # NaN too: a NaN depth is never near
                    continue
                if e >= -_SURE_MM and not abs(depth[i, j] - (p[2] - t / n[2])) <= half:
                    continue
                out[m] = i * ny + j
                m += 1
    return m


if available:
    _near = jit(_near)


def near(
    depth_mm: npt.NDArray[np.float64],
    k_index: npt.NDArray[np.int32],
    x_mm: npt.NDArray[np.float64],
    y_mm: npt.NDArray[np.float64],
    point_mm: npt.NDArray[np.float64],
    normal: npt.NDArray[np.float64],
    half_mm: float,
    *,
    min_k: int = 0,
) -> npt.NDArray[np.intp]:
    """The flat indices, ascending, of the A-scans of the (nx, ny) grid with a return
    (``k_index`` >= 0) within ``half_mm`` of the plane's depth (oct z); ``min_k``: only
    those whose return starts at or beyond that sample (at least 0)."""
    out = np.empty(depth_mm.size, np.intp)
    ny = depth_mm.shape[1]
    m = _near(
        np.ascontiguousarray(depth_mm, np.float64),
        np.ascontiguousarray(k_index),
        np.ascontiguousarray(x_mm, np.float64),
        np.ascontiguousarray(y_mm, np.float64),
        np.ascontiguousarray(point_mm, np.float64),
        np.ascontiguousarray(normal, np.float64),
        float(half_mm),
        max(0, int(min_k)),
        np.empty(ny, np.float64),
        out,
    )
    return out[:m].copy()


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    t0 = time.perf_counter()
    if available:
        z = np.zeros(3)
        near(np.zeros((2, 2)), np.zeros((2, 2), np.int32), z[:2], z[:2], z, np.eye(3)[2], 0.1)
    return time.perf_counter() - t0
