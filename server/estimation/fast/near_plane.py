"""The A-scans whose first return lies within a band of a plane, in one pass over the grid
(issue 27): ``interfaces.near_plane``'s plain form builds the plane's depth map, its distance
map, a mask and then its indices (four full-grid passes and temporaries, ~0.4 ms on the full
grid); this kernel computes each A-scan's plane depth with the same IEEE operations in the
same order (no fused multiply-add) and keeps its index: the same indices
(``tests/estimation/test_speed_oracles.py``). Caching as ``surface_fast``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit


def _near(
    depth: Any,
    k: Any,
    x: Any,
    y: Any,
    p: Any,
    n: Any,
    half: float,
    out: Any,
) -> int:
    """Flat indices (row-major) of the A-scans with k >= 0 and |depth - plane| <= ``half``
    into ``out``; how many."""
    nx, ny = depth.shape
    m = 0
    for i in range(nx):
        dx = n[0] * (x[i] - p[0])
        for j in range(ny):
            if k[i, j] >= 0:
                zp = p[2] - (dx + n[1] * (y[j] - p[1])) / n[2]
                if abs(depth[i, j] - zp) <= half:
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
) -> npt.NDArray[np.intp]:
    """The flat indices, ascending, of the A-scans of the (nx, ny) grid with a return
    (``k_index`` >= 0) within ``half_mm`` of the plane's depth (oct z)."""
    out = np.empty(depth_mm.size, np.intp)
    m = _near(
        np.ascontiguousarray(depth_mm, np.float64),
        np.ascontiguousarray(k_index),
        np.ascontiguousarray(x_mm, np.float64),
        np.ascontiguousarray(y_mm, np.float64),
        np.ascontiguousarray(point_mm, np.float64),
        np.ascontiguousarray(normal, np.float64),
        float(half_mm),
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
