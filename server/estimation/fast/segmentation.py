"""One pass per operation for the segmentation's heaviest image work (issue 11 point 3):
the 3x3 median of the depth map (and the keep mask it decides), the 3x3 box and the
cross-shaped dilation (scipy's default) of the kept mask, the connected components, as numba
kernels over the grid; the platform plane's in ``plane_fast``.

The plain versions in ``segmentation`` (numpy: the median's sorting network runs 19
exchanges over nine shifted copies of the image, two passes each; scipy's iterated
dilation) stay as the oracle: ``tests/estimation/test_surface_fast.py`` asserts the same
segmentation.
The median is the same network per pixel (np.minimum / np.maximum, so NaNs propagate
alike), the mask exact booleans; the keep mask's median by sorted columns (the same value
where the image holds no NaN, the network where it does: ``test_median_keep_fast.py``).
Loops are branch-free where they can be (a short-circuit ``and`` per pixel keeps LLVM from
vectorising: 4x slower, measured). Caching as ``surface_fast``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast import plane as plane_fast
from server.estimation.fast.jit import available, jit

BoolArray = npt.NDArray[np.bool_]


def _s(a: Any, b: Any) -> tuple[Any, Any]:
    """One exchange of the network: (min, max), as np.minimum / np.maximum (NaN kept)."""
    return np.minimum(a, b), np.maximum(a, b)


def _median9(
    v0: Any, v1: Any, v2: Any, v3: Any, v4: Any, v5: Any, v6: Any, v7: Any, v8: Any
) -> Any:
    """The median of nine values: Paeth's 19 exchanges (``segmentation._median9``'s, same
    window order), on locals so that LLVM vectorises the caller's loop over a row (an array
    of nine per pixel does not vectorise: measured slower than numpy)."""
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
    return v4


def _median_at(r0: Any, r1: Any, r2: Any, j: int) -> Any:
    """The median of the 3x3 window at column ``j`` of three padded rows (the row views
    taken once per row by the caller, so that its loop over ``j`` vectorises)."""
    return _median9(
        r0[j], r0[j + 1], r0[j + 2], r1[j], r1[j + 1], r1[j + 2], r2[j], r2[j + 1], r2[j + 2]
    )


def _median3(p: Any, out: Any) -> None:
    """3x3 median of the edge-padded image ``p`` (nx + 2, ny + 2) into ``out`` (nx, ny)."""
    nx, ny = out.shape
    for i in range(nx):
        r0 = p[i]
        r1 = p[i + 1]
        r2 = p[i + 2]
        o = out[i]
        for j in range(ny):
            o[j] = _median_at(r0, r1, r2, j)


def _median_keep(p: Any, valid: Any, tolerance: Any, out: Any) -> None:
    """``valid & (|image - median3| <= tolerance)`` for the edge-padded image ``p``: the
    median as ``_median3`` has it, the comparison in the image's own precision (numpy's,
    with ``tolerance`` of the image's dtype)."""
    nx, ny = out.shape
    for i in range(nx):
        r0 = p[i]
        r1 = p[i + 1]
        r2 = p[i + 2]
        for j in range(ny):
            m = _median_at(r0, r1, r2, j)
            out[i, j] = valid[i, j] & (abs(r1[j + 1] - m) <= tolerance)


def _median_keep_columns(p: Any, valid: Any, tolerance: Any, out: Any, cols: Any) -> bool:
    """``_median_keep``'s mask by sorted columns: each padded column's three values of a row
    sorted once (``cols``: low, middle, high), a window's median the median of its columns'
    largest low, median middle and smallest high (the nine values' median: the same value,
    the network's 38 min / max a pixel down to ~12; 0.55 -> 0.07 ms on the full grid).
    False, the mask unfinished, at a NaN: the network's np.minimum rules decide there."""
    nx, ny = out.shape
    lo, mid, hi = cols[0], cols[1], cols[2]
    for i in range(nx):
        r0 = p[i]
        r1 = p[i + 1]
        r2 = p[i + 2]
        seen_nan = False
        for c in range(ny + 2):
            a, b, d = r0[c], r1[c], r2[c]
            seen_nan |= (a != a) | (b != b) | (d != d)
            x, y = min(a, b), max(a, b)
            y, z = min(y, d), max(y, d)
            lo[c], mid[c], hi[c] = min(x, y), max(x, y), z
        if seen_nan:
            return False
        for j in range(ny):
            low = max(max(lo[j], lo[j + 1]), lo[j + 2])
            high = min(min(hi[j], hi[j + 1]), hi[j + 2])
            a, b, d = mid[j], mid[j + 1], mid[j + 2]
            m = max(min(a, b), min(max(a, b), d))
            m = max(min(low, m), min(max(low, m), high))
            out[i, j] = valid[i, j] & (abs(r1[j + 1] - m) <= tolerance)
    return True


def _depth_image(depth: Any, valid: Any, missing: Any, out: Any) -> None:
    """``depth`` as float32 with ``missing`` where not ``valid`` (``astype`` then ``copyto``
    with a negated mask: 0.7 ms on the full grid; this one pass ~0.1)."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = np.float32(depth[i, j]) if valid[i, j] else missing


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
            n += mask[i, j] & (k[i, j] >= 0)  # branch-free: the loop vectorises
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


def _label8(mask: Any, lab: Any, parent: Any, remap: Any, sizes: Any) -> int:
    """``scipy.ndimage.label`` with the 3x3 structure (8-connectivity) into ``lab`` (zeros):
    provisional labels joined by union-find in one raster pass, then each component numbered
    in the raster order of its first pixel, as scipy numbers them, its pixels counted into
    ``sizes`` (zeros, index 0 unused); the count. The scan's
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
                sizes[remap[r]] += 1
    return n


def _select_labels(lab: Any, good: Any, out: Any) -> None:
    """``out = good[lab]`` (booleans per label) without numpy's fancy-index machinery."""
    for i in range(lab.shape[0]):
        for j in range(lab.shape[1]):
            out[i, j] = good[lab[i, j]]


if available:
    _find = jit(_find, inline=True)
    _union = jit(_union, inline=True)
    _label8 = jit(_label8)
    count_points = jit(count_points)
    mask_points = jit(mask_points)
    _s = jit(_s, inline=True)
    _median9 = jit(_median9, inline=True)
    _median_at = jit(_median_at, inline=True)
    _median3 = jit(_median3)
    _median_keep = jit(_median_keep)
    _median_keep_columns = jit(_median_keep_columns)
    _depth_image = jit(_depth_image)
    _select_labels = jit(_select_labels)
    _dilate_cross = jit(_dilate_cross)
    _box3_rows = jit(_box3_rows)
    _box3_cols = jit(_box3_cols)


def median3(image: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """3x3 median of a 2D image (the edge replicated)."""
    out = np.empty_like(image)
    _median3(np.pad(image, 1, mode="edge"), out)
    return out


def depth_image(
    depth_mm: npt.NDArray[np.floating], valid: BoolArray, missing_mm: float
) -> npt.NDArray[np.float32]:
    """The depth map as float32, ``missing_mm`` where there is no surface."""
    out = np.empty(depth_mm.shape, np.float32)
    _depth_image(
        np.ascontiguousarray(depth_mm), np.ascontiguousarray(valid), np.float32(missing_mm), out
    )
    return out


def median_keep(image: npt.NDArray[np.floating], valid: BoolArray, tolerance: float) -> BoolArray:
    """``valid & (np.abs(image - median3(image)) <= tolerance)`` in one pass."""
    out = np.empty(image.shape, np.bool_)
    tol = image.dtype.type(tolerance)  # numpy compares a float32 image with a float32 scalar
    p, v = np.pad(image, 1, mode="edge"), np.ascontiguousarray(valid)
    if not _median_keep_columns(p, v, tol, out, np.empty((3, p.shape[1]), p.dtype)):
        _median_keep(p, v, tol, out)  # a NaN: the network's own rules for it
    return out


def dilate_cross(mask: BoolArray, iterations: int) -> BoolArray:
    """Dilation by the 4-neighbour cross, ``iterations`` times (scipy's default)."""
    cur = np.array(mask, dtype=np.bool_, order="C")
    nxt = np.empty_like(cur)
    for _ in range(iterations):
        _dilate_cross(cur.view(np.uint8), nxt.view(np.uint8))  # 0 / 1 bytes: ORs stay 0 / 1
        cur, nxt = nxt, cur
    return cur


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
    lab, sizes = label8_sizes(mask)
    return lab, len(sizes) - 1


def label8_sizes(mask: BoolArray) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int64]]:
    """``label8``'s labels and each component's pixel count (``np.bincount`` of the labels,
    index 0 for the background set to 0), counted in the same pass."""
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    lab = np.zeros(m.shape, np.int32)
    sizes = np.zeros(m.size + 1, np.int64)
    n = _label8(m, lab, np.empty(m.size + 1, np.int32), np.zeros(m.size + 1, np.int32), sizes)
    return lab, sizes[: n + 1]


def select_labels(labels: npt.NDArray[np.int32], good: BoolArray) -> BoolArray:
    """``good[labels]``: the pixels of the labels marked good."""
    out = np.empty(labels.shape, np.bool_)
    _select_labels(np.ascontiguousarray(labels), np.ascontiguousarray(good, dtype=np.bool_), out)
    return out


def warm_up() -> float:
    """Compile (or load) the kernels for float32 depth maps and boolean masks; seconds."""
    t0 = time.perf_counter()
    if available:
        median3(np.zeros((3, 3), np.float32))
        median_keep(np.zeros((3, 3), np.float32), np.ones((3, 3), np.bool_), 0.05)
        depth_image(np.zeros((3, 3)), np.ones((3, 3), np.bool_), 1.0e6)
        select_labels(label8(np.ones((3, 3), np.bool_))[0], np.ones(2, np.bool_))
        dilate_cross(np.zeros((3, 3), np.bool_), 1)
        box3(np.zeros((3, 3), np.bool_), erode=True)
        mask, k = np.ones((2, 2), np.bool_), np.zeros((2, 2), np.int32)
        label8(mask)
        count_points(mask, k)
        pts, ij = np.empty((4, 3)), np.empty((4, 2), np.intp)
        mask_points(mask, k, np.zeros((2, 2)), np.zeros(2), np.zeros(2), pts, ij)
    return time.perf_counter() - t0 + plane_fast.warm_up()
