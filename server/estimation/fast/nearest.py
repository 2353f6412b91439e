"""Nearest-neighbour queries within a distance onto a small cloud, by a uniform cell grid
(issue 11 point 3): ``cKDTree.query(k=1, distance_upper_bound=...)``'s answer in a third of
its time on the ICP stage's clouds.

Why: the scale fit after ICP (``icp_scale.fit_similarity``) queries the reference's coarse
cloud (~1 200 points, one per 50 µm voxel) eight times an estimate, and each query of its
~1 200 current points cost ~0.55 ms in scipy (~450 ns a point: its tree walk and its call's
set-up), half of the fit's time. The clouds are voxel-downsampled surfaces, so a grid of
cells of about a voxel holds a point or none per cell and a match lies in the 27 cells
around the query's: the walk visits the cells in order of the least distance a point in
them can have from the query and stops once that passes the nearest found.

The same answer as ``cKDTree``: the nearest point with a distance below the bound (its index,
the distance; ``inf`` and ``n`` where none), exact, ties and a distance equal to the bound
aside (squared distances rounded alike or not; neither happens on measured clouds).
``scale_loops`` calls ``_query`` from its kernels: a change to it must touch that file too.
"""

from __future__ import annotations

import functools
import math
import threading

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit, jit_nrt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
_MAX_CELLS = 1 << 21
"""Cells at most (16 MiB of offsets): a cloud spread wider gets larger cells."""


class CellIndex:
    """A cloud's points bucketed by cells of ``cell_mm`` (a duck of ``cKDTree`` for
    ``query(points, k=1, distance_upper_bound=...)`` and ``data``). ``columns``: by (x, y)
    columns of every depth instead, for a surface seen from above (a point or two a column):
    9 columns visited where 27 cells were, the planar distance bounding the 3D one (twice as
    fast on the ICP stage's clouds, measured). ``remember``: the last so many queries' answers
    kept, and given again to a query of the very same points within the same or a smaller
    bound (a reference's index: its pipeline asks the same of a cloud 2-3 times, issue 27)."""

    def __init__(
        self, points_mm: npt.ArrayLike, cell_mm: float, *, columns: bool = False, remember: int = 0
    ) -> None:
        self.data = np.ascontiguousarray(points_mm, dtype=np.float64)
        if self.data.ndim != 2 or self.data.shape[1] != 3 or len(self.data) == 0:
            raise ValueError(f"a cloud is (n >= 1, 3), got {self.data.shape}")
        lo = self.data.min(axis=0)
        extent = self.data.max(axis=0) - lo
        if columns:  # one cell deep: (x, y) columns, whatever the depth (a surface's points)
            extent[2] = 0.0
        cell = float(cell_mm)
        while np.prod(np.floor(extent / cell) + 1.0) > _MAX_CELLS:
            cell *= 2.0
        self.columns = columns
        self.cell_mm = cell
        self.origin = lo
        self.dims = (np.floor(extent / cell) + 1.0).astype(np.int64)
        # The points in cell order, contiguous: a query reads a cell's points in a row, not
        # through ``order`` (the same points in the same order: the same answers; ~12 % less
        # of the kernel's time on the ICP stage's queries, measured).
        self.order, self.starts, self._by_cell = (_bucket if available else _bucket_plain)(
            self.data, lo, cell, self.dims
        )
        self._offsets: dict[float, tuple[IntArray, FloatArray]] = {}
        self._remember = remember
        self._memo: list[tuple[FloatArray, float, FloatArray, IntArray]] = []
        self._memo_lock = threading.Lock()

    def _offsets_for(self, bound_mm: float) -> tuple[IntArray, FloatArray]:
        """Cell offsets (o, 3) that can hold a point within ``bound_mm`` of a query, by the
        least squared distance a point there can have from it (the query is anywhere in its
        own cell: (|o| - 1) cells per axis), ascending."""
        got = self._offsets.get(bound_mm)
        if got is None:
            got = _offsets(self.cell_mm, bound_mm, self.columns)
            self._offsets[bound_mm] = got
        return got

    def query(
        self, points_mm: npt.ArrayLike, k: int = 1, distance_upper_bound: float = math.inf
    ) -> tuple[FloatArray, IntArray]:
        """(distance, index) of each point's nearest cloud point closer than the bound
        (``inf``, ``len(data)``: none), as ``cKDTree.query`` with ``k=1``."""
        if k != 1 or not math.isfinite(distance_upper_bound):
            raise ValueError("k=1 and a finite distance_upper_bound only")
        Y = np.ascontiguousarray(points_mm, dtype=np.float64)
        if self._remember and (got := self._recall(Y, float(distance_upper_bound))) is not None:
            return got
        offsets, lb2 = self._offsets_for(float(distance_upper_bound))
        d = np.empty(len(Y))
        j = np.empty(len(Y), np.int64)
        _query(
            Y, self._by_cell, self.order, self.starts, self.origin, self.dims, self.cell_mm,
            offsets, lb2, float(distance_upper_bound) ** 2, self.columns, d, j,
        )  # fmt: skip
        if self._remember:
            with self._memo_lock:
                entry = (Y.copy(), float(distance_upper_bound), d.copy(), j.copy())
                self._memo = [*self._memo, entry][-self._remember :]
        return d, j

    def _recall(self, Y: FloatArray, bound_mm: float) -> tuple[FloatArray, IntArray] | None:
        """A remembered query's answer for these very points (``remember``), asked within the
        same or a larger bound (the same nearest point, cut at this bound: the cells are
        walked in the same order and the walk stops at the same one); None where none is."""
        with self._memo_lock:
            memo = list(self._memo)
        for X, bound, d, j in reversed(memo):
            same = X.shape == Y.shape and (len(Y) == 0 or bool((X[0] == Y[0]).all()))
            if bound >= bound_mm and same and np.array_equal(X, Y):  # the first row: most misses
                if bound == bound_mm:
                    return d.copy(), j.copy()
                far = ~(d < bound_mm)
                return np.where(far, math.inf, d), np.where(far, len(self.data), j)
        return None


@functools.lru_cache(maxsize=64)
def _offsets(cell_mm: float, bound_mm: float, columns: bool) -> tuple[IntArray, FloatArray]:
    """``CellIndex._offsets_for``'s, the same for every index of these cells: kept across
    them (a matched fraction's and the match check's index are built anew for each cloud,
    their offsets from the same cell and bound; never written)."""
    r = math.ceil(bound_mm / cell_mm) + 1
    rz = 0 if columns else r
    o = np.stack(tuple(np.mgrid[-r : r + 1, -r : r + 1, -rz : rz + 1]), axis=-1).reshape(-1, 3)
    lb2 = ((np.maximum(np.abs(o) - 1, 0) * cell_mm) ** 2).sum(axis=1)
    keep = np.argsort(lb2, kind="stable")
    keep = keep[lb2[keep] < bound_mm**2]
    # Not flagged read-only: numba would compile ``_query`` again for such arrays.
    return np.ascontiguousarray(o[keep], dtype=np.int64), lb2[keep].astype(np.float64)


def _bucket_plain(
    P: FloatArray, lo: FloatArray, cell: float, dims: IntArray
) -> tuple[IntArray, IntArray, FloatArray]:
    """(order, starts, the points in cell order) of ``P`` in cells of ``cell`` from ``lo``
    (``dims`` of them per axis): a stable sort by cell, ``_bucket``'s oracle."""
    ijk = np.minimum(np.floor((P - lo) / cell).astype(np.int64), dims - 1)
    cid = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(cid, kind="stable").astype(np.int64)
    counts = np.bincount(cid, minlength=int(np.prod(dims)))
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return order, starts, np.ascontiguousarray(P[order])


def _bucket(
    P: FloatArray, lo: FloatArray, cell: float, dims: IntArray
) -> tuple[IntArray, IntArray, FloatArray]:
    """``_bucket_plain`` by a counting sort in one kernel (the same cells from the same
    floats, the same stable order: the same arrays; a fifth of its time on a matched
    fraction's 1 300 points, where the numpy calls' set-up was most of it, issue 27)."""
    n = P.shape[0]
    d0, d1, d2 = dims[0], dims[1], dims[2]
    cid = np.empty(n, np.int64)
    starts = np.zeros(d0 * d1 * d2 + 1, np.int64)
    for p in range(n):
        a = min(np.int64(math.floor((P[p, 0] - lo[0]) / cell)), d0 - 1)
        b = min(np.int64(math.floor((P[p, 1] - lo[1]) / cell)), d1 - 1)
        c = min(np.int64(math.floor((P[p, 2] - lo[2]) / cell)), d2 - 1)
        cid[p] = (a * d1 + b) * d2 + c
        starts[cid[p] + 1] += 1
    for k in range(1, starts.shape[0]):
        starts[k] += starts[k - 1]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int64)
    by_cell = np.empty((n, 3))
    for p in range(n):
        s = fill[cid[p]]
        fill[cid[p]] = s + 1
        order[s] = p
        by_cell[s, 0] = P[p, 0]
        by_cell[s, 1] = P[p, 1]
        by_cell[s, 2] = P[p, 2]
    return order, starts, by_cell


def _query(
    Y: FloatArray,
    by_cell: FloatArray,
    order: IntArray,
    starts: IntArray,
    origin: FloatArray,
    dims: IntArray,
    cell: float,
    offsets: IntArray,
    lb2: FloatArray,
    r2: float,
    columns: bool,
    d_out: FloatArray,
    j_out: IntArray,
) -> None:
    """Each query's nearest point: ``by_cell`` the points in cell order (``order[s]`` the
    cloud's index of the ``s``-th), a cell's points from ``starts[cell]``."""
    n = by_cell.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    for p in range(Y.shape[0]):
        y0, y1, y2 = Y[p, 0], Y[p, 1], Y[p, 2]
        d_out[p] = math.inf
        j_out[p] = n
        u0 = (y0 - origin[0]) / cell
        u1 = (y1 - origin[1]) / cell
        u2 = (y2 - origin[2]) / cell
        if not (abs(u0) < 1e9 and abs(u1) < 1e9 and abs(u2) < 1e9):
            continue  # far off the cloud, or not finite
        c0, c1, c2 = math.floor(u0), math.floor(u1), math.floor(u2)
        if columns:
            c2 = 0  # the column holds every depth: its planar distance bounds the 3D one
        best = r2
        bs = -1
        for o in range(lb2.shape[0]):
            if lb2[o] >= best:
                break  # no cell further on can hold a point nearer than the nearest found
            a = c0 + offsets[o, 0]
            b = c1 + offsets[o, 1]
            c = c2 + offsets[o, 2]
            if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
                continue
            cid = (a * ny + b) * nz + c
            for s in range(starts[cid], starts[cid + 1]):
                e0 = y0 - by_cell[s, 0]
                e1 = y1 - by_cell[s, 1]
                e2 = y2 - by_cell[s, 2]
                d2 = e0 * e0 + e1 * e1 + e2 * e2
                if d2 < best:
                    best = d2
                    bs = s
        if bs >= 0:
            d_out[p] = math.sqrt(best)
            j_out[p] = order[bs]


if available:
    _query = jit(_query)
    _bucket = jit_nrt(_bucket)


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        CellIndex(np.eye(3), 0.5).query(np.eye(3) + 0.1, distance_upper_bound=1.0)
    return time.perf_counter() - t0
