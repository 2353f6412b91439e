"""``pca``'s shared support (``pca_support``) laid on its grid in one pass per round (issue 27):
each point's grid coordinates and cell, whether it lies on the grid, the box of the cells it
covers, and the footprint on that box. numpy took ~0.5 ms a round for these on the full grid's
fly (a floor, a cast, four comparisons and an ``all`` over (n, 2) temporaries, then the box's
reductions and a fancy-indexed store), five rounds an estimate; the same arithmetic per point
here (a subtraction, a division, a floor: IEEE's, so the same bits), so the same support and
pose to the bit (``tests/estimation/test_support_oracle.py``)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

BoolArray = npt.NDArray[np.bool_]


def _cells(
    P: Any, lo0: float, lo1: float, pitch: float, nx: int, ny: int, g: Any, ij: Any, ok: Any
) -> tuple[int, int, int, int]:
    """``g`` = (P[:, :2] - lo) / pitch, ``ij`` its floor, ``ok`` on the (nx, ny) grid; the
    box (i0, i1, j0, j1) of the cells on the grid (i0 > i1: none)."""
    i0, i1, j0, j1 = nx, -1, ny, -1
    for a in range(P.shape[0]):
        gx = (P[a, 0] - lo0) / pitch
        gy = (P[a, 1] - lo1) / pitch
        g[a, 0] = gx
        g[a, 1] = gy
        i = math.floor(gx)
        j = math.floor(gy)
        ij[a, 0] = i
        ij[a, 1] = j
        on = i >= 0 and j >= 0 and i < nx and j < ny
        ok[a] = on
        if on:
            i0, i1, j0, j1 = min(i0, i), max(i1, i), min(j0, j), max(j1, j)
    return i0, i1, j0, j1


def _mark(ij: Any, ok: Any, i0: int, j0: int, mask: Any) -> None:
    """``mask`` (the box from (i0, j0)) True at the cells of the points on the grid."""
    for a in range(ij.shape[0]):
        if ok[a]:
            mask[ij[a, 0] - i0, ij[a, 1] - j0] = True


def _lookup(ij: Any, ok: Any, grid_mask: Any, out: Any) -> None:
    """``out`` True for the points on the grid whose cell ``grid_mask`` holds."""
    for a in range(ij.shape[0]):
        out[a] = ok[a] and grid_mask[ij[a, 0], ij[a, 1]]


if available:
    _cells = jit(_cells)
    _mark = jit(_mark)
    _lookup = jit(_lookup)


def cells(
    points_mm: npt.NDArray[np.float64],
    lo_mm: npt.NDArray[np.float64],
    pitch_mm: float,
    shape: tuple[int, int],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp], BoolArray, tuple[int, int, int, int]]:
    """The points' grid coordinates (cell units), cells, whether on the grid, and the box
    (i0, i1, j0, j1, inclusive) of their cells on it (i0 > i1: none is)."""
    P = np.ascontiguousarray(points_mm, dtype=np.float64)
    n = len(P)
    g = np.empty((n, 2), np.float64)
    ij = np.empty((n, 2), np.intp)
    ok = np.empty(n, np.bool_)
    box = _cells(
        P, float(lo_mm[0]), float(lo_mm[1]), float(pitch_mm), shape[0], shape[1], g, ij, ok
    )
    return g, ij, ok, box


def mark(ij: npt.NDArray[np.intp], ok: BoolArray, i0: int, j0: int, mask: BoolArray) -> None:
    """Set ``mask`` (a box of the grid from cell (i0, j0)) at the points' cells on the grid."""
    _mark(ij, ok, i0, j0, mask)


def lookup(ij: npt.NDArray[np.intp], ok: BoolArray, grid_mask: BoolArray) -> BoolArray:
    """Which points lie on the grid in a cell that ``grid_mask`` holds."""
    out = np.empty(len(ij), np.bool_)
    _lookup(ij, ok, np.ascontiguousarray(grid_mask), out)
    return out


def warm_up() -> float:
    """Compile (or load) the kernels; seconds."""
    t0 = time.perf_counter()
    if available:
        _, ij, ok, _ = cells(np.zeros((2, 3)), np.zeros(2), 1.0, (2, 2))
        mark(ij, ok, 0, 0, np.zeros((2, 2), np.bool_))
        lookup(ij, ok, np.zeros((2, 2), np.bool_))
    return time.perf_counter() - t0
