"""One pass per operation for the segmentation's heaviest image work (issue 11 point 3):
the 3x3 median of the depth map and the cross-shaped dilation (scipy's default) of the kept
mask, as numba kernels over the grid.

The plain versions in ``segmentation`` (numpy: the median's sorting network runs 19
exchanges over nine shifted copies of the image, two passes each; scipy's iterated
dilation) stay as the oracle: ``tests/test_surface_fast.py`` asserts the same segmentation.
The median is the same network per pixel (np.minimum / np.maximum, so NaNs propagate
alike), the mask exact booleans. The 3x3 box erosion / dilation stays numpy's (vectorised
over whole rows of booleans: a numba loop per pixel measured 20x slower). Caching as
``surface_fast``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.servo.surface_fast import _jit, available

BoolArray = npt.NDArray[np.bool_]


def _s(a: Any, b: Any) -> tuple[Any, Any]:
    """One exchange of the network: (min, max), as np.minimum / np.maximum (NaN kept)."""
    return np.minimum(a, b), np.maximum(a, b)


def _median3(p: Any, out: Any) -> None:
    """3x3 median of the edge-padded image ``p`` (nx + 2, ny + 2) into ``out`` (nx, ny): Paeth's
    19 exchanges (``segmentation._median9``'s, same window order) on nine local values, so
    that LLVM vectorises the loop over a row (an array of nine per pixel does not vectorise:
    measured slower than numpy)."""
    nx, ny = out.shape
    for i in range(nx):
        r0 = p[i]
        r1 = p[i + 1]
        r2 = p[i + 2]
        o = out[i]
        for j in range(ny):
            v0, v1, v2 = r0[j], r0[j + 1], r0[j + 2]
            v3, v4, v5 = r1[j], r1[j + 1], r1[j + 2]
            v6, v7, v8 = r2[j], r2[j + 1], r2[j + 2]
            v1, v2 = _s(v1, v2)
            v4, v5 = _s(v4, v5)
            v7, v8 = _s(v7, v8)
            v0, v1 = _s(v0, v1)
            v3, v4 = _s(v3, v4)
            v6, v7 = _s(v6, v7)
            v1, v2 = _s(v1, v2)
            v4, v5 = _s(v4, v5)
            v7, v8 = _s(v7, v8)
            v0, v3 = _s(v0, v3)
            v5, v8 = _s(v5, v8)
            v4, v7 = _s(v4, v7)
            v3, v6 = _s(v3, v6)
            v1, v4 = _s(v1, v4)
            v2, v5 = _s(v2, v5)
            v4, v7 = _s(v4, v7)
            v4, v2 = _s(v4, v2)
            v6, v4 = _s(v6, v4)
            v4, v2 = _s(v4, v2)
            o[j] = v4


def _dilate_cross(src: Any, dst: Any) -> None:
    """One step of ``scipy.ndimage.binary_dilation``'s default: the 4-neighbour cross,
    nothing beyond the grid (its border value 0), ``src`` into ``dst`` (both uint8 views of
    booleans: branch-free ORs over whole rows vectorise; the short-circuit ``or`` per pixel
    did not, 0.47 ms a step on the full grid)."""
    nx, ny = src.shape
    for i in range(nx):
        s = src[i]
        d = dst[i]
        d[0] = s[0] | s[min(1, ny - 1)]
        for j in range(1, ny - 1):
            d[j] = s[j - 1] | s[j] | s[j + 1]
        d[ny - 1] = s[max(ny - 2, 0)] | s[ny - 1]
        if i > 0:
            u = src[i - 1]
            for j in range(ny):
                d[j] |= u[j]
        if i + 1 < nx:
            w = src[i + 1]
            for j in range(ny):
                d[j] |= w[j]


def _plane_height(depth: Any, hx: Any, hy: Any, p2: float, n2: float, out: Any) -> None:
    """``segmentation._Grid.height``: (depth - p2) * n2 + (hx[i] + hy[j]), the same IEEE
    operations in the same order (float64; no fused multiply-add), in one pass."""
    nx, ny = out.shape
    for i in range(nx):
        d = depth[i]
        o = out[i]
        x = hx[i]
        for j in range(ny):
            o[j] = (np.float64(d[j]) - p2) * n2 + (x + hy[j])


def _box3_rows(src: Any, dst: Any, erode: bool) -> None:
    """The 3x3 box's first, separable half: along axis 0, the edge replicated."""
    nx, ny = src.shape
    for i in range(nx):
        a = src[max(i - 1, 0)]
        b = src[i]
        c = src[min(i + 1, nx - 1)]
        d = dst[i]
        if erode:
            for j in range(ny):
                d[j] = a[j] & b[j] & c[j]
        else:
            for j in range(ny):
                d[j] = a[j] | b[j] | c[j]


def _box3_cols(src: Any, dst: Any, erode: bool) -> None:
    """The second half: along axis 1, the edge replicated."""
    nx, ny = src.shape
    for i in range(nx):
        s = src[i]
        d = dst[i]
        if erode:
            d[0] = s[0] & s[min(1, ny - 1)]
            for j in range(1, ny - 1):
                d[j] = s[j - 1] & s[j] & s[j + 1]
            d[ny - 1] = s[max(ny - 2, 0)] & s[ny - 1]
        else:
            d[0] = s[0] | s[min(1, ny - 1)]
            for j in range(1, ny - 1):
                d[j] = s[j - 1] | s[j] | s[j + 1]
            d[ny - 1] = s[max(ny - 2, 0)] | s[ny - 1]


def count_points(mask: Any, k: Any) -> int:
    """A-scans within ``mask`` (2D booleans) with a surface (``k`` >= 0)."""
    n = 0
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            n += mask[i, j] and k[i, j] >= 0
    return n


def mask_points(mask: Any, k: Any, depth: Any, x: Any, y: Any, pts: Any, ij: Any) -> None:
    """``SurfaceMap.points``: (x, y, depth) and (i, j) of those A-scans, row-major."""
    n = 0
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            if mask[i, j] and k[i, j] >= 0:
                pts[n, 0] = x[i]
                pts[n, 1] = y[j]
                pts[n, 2] = depth[i, j]
                ij[n, 0] = i
                ij[n, 1] = j
                n += 1


def _find(parent: Any, a: int) -> int:
    """The root of provisional label ``a``, the path halved on the way."""
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


def _union(parent: Any, a: int, b: int) -> int:
    """Join the sets of provisional labels ``a`` and ``b`` (the smaller root stays); it."""
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra < rb:
        parent[rb] = ra
        return ra
    parent[ra] = rb
    return rb


def _label8(mask: Any, lab: Any, parent: Any, remap: Any) -> int:
    """``scipy.ndimage.label`` with the 3x3 structure (8-connectivity) into ``lab`` (zeros):
    provisional labels joined by union-find in one raster pass, then each component numbered
    in the raster order of its first pixel, as scipy numbers them; the count. The scan's
    decision tree (Wu et al.): a labelled pixel above already joins the left, upper-left and
    upper-right ones (each touched it or a pixel beside it when it was scanned), so only
    the upper-right one and the left or upper-left one can still need a union."""
    nx, ny = mask.shape
    nxt = 1
    for i in range(nx):
        for j in range(ny):
            if not mask[i, j]:
                continue
            m = lab[i - 1, j] if i > 0 else 0
            if m == 0:
                ur = lab[i - 1, j + 1] if i > 0 and j + 1 < ny else 0
                ul = lab[i - 1, j - 1] if i > 0 and j > 0 else 0
                lf = lab[i, j - 1] if j > 0 else 0
                other = ul if ul != 0 else lf
                if ur != 0:
                    m = _union(parent, ur, other) if other != 0 else ur
                elif other != 0:
                    m = other
                else:
                    parent[nxt] = nxt
                    m = nxt
                    nxt += 1
            lab[i, j] = m
    n = 0
    for i in range(nx):
        for j in range(ny):
            q = lab[i, j]
            if q:
                r = _find(parent, q)
                if remap[r] == 0:
                    n += 1
                    remap[r] = n
                lab[i, j] = remap[r]
    return n


if available:
    _find = _jit(_find)
    _union = _jit(_union)
    _label8 = _jit(_label8)
    count_points = _jit(count_points)
    mask_points = _jit(mask_points)
    _s = _jit(_s)
    _median3 = _jit(_median3)
    _dilate_cross = _jit(_dilate_cross)
    _plane_height = _jit(_plane_height)
    _box3_rows = _jit(_box3_rows)
    _box3_cols = _jit(_box3_cols)


def median3(image: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """3x3 median of a 2D image (the edge replicated)."""
    out = np.empty_like(image)
    _median3(np.pad(image, 1, mode="edge"), out)
    return out


def dilate_cross(mask: BoolArray, iterations: int) -> BoolArray:
    """Dilation by the 4-neighbour cross, ``iterations`` times (scipy's default)."""
    cur = np.array(mask, dtype=np.bool_, order="C")
    nxt = np.empty_like(cur)
    for _ in range(iterations):
        _dilate_cross(cur.view(np.uint8), nxt.view(np.uint8))  # 0 / 1 bytes: ORs stay 0 / 1
        cur, nxt = nxt, cur
    return cur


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


def box3(mask: BoolArray, *, erode: bool) -> BoolArray:
    """3x3 erosion (all) or dilation (any), the grid's edge replicated."""
    src = np.ascontiguousarray(mask, dtype=np.bool_)
    tmp = np.empty_like(src)
    out = np.empty_like(src)
    _box3_rows(src, tmp, bool(erode))
    _box3_cols(tmp, out, bool(erode))
    return out


def label8(mask: BoolArray) -> tuple[npt.NDArray[np.int32], int]:
    """``ndimage.label(mask, structure=np.ones((3, 3)))``: the same labels and count (its
    1.1 ms on the full grid; this ~0.3)."""
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    lab = np.zeros(m.shape, np.int32)
    n = _label8(m, lab, np.empty(m.size + 1, np.int32), np.zeros(m.size + 1, np.int32))
    return lab, n


def warm_up() -> float:
    """Compile (or load) the kernels for float32 depth maps and boolean masks; seconds."""
    t0 = time.perf_counter()
    if available:
        median3(np.zeros((3, 3), np.float32))
        dilate_cross(np.zeros((3, 3), np.bool_), 1)
        box3(np.zeros((3, 3), np.bool_), erode=True)
        plane_height(np.zeros((3, 3), np.float32), np.zeros(3), np.zeros(3), 0.0, 1.0)
        mask, k = np.ones((2, 2), np.bool_), np.zeros((2, 2), np.int32)
        label8(mask)
        count_points(mask, k)
        pts, ij = np.empty((4, 3)), np.empty((4, 2), np.intp)
        mask_points(mask, k, np.zeros((2, 2)), np.zeros(2), np.zeros(2), pts, ij)
    return time.perf_counter() - t0
