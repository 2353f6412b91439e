"""A cloud on a regular (x, y) lattice (one point per A-scan) as an image of point indices:
what ICP's lattice target (``fast.icp_fine``) and the normals' filter (``icp_normals``) both
read."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray


def _lattice(v: FloatArray) -> tuple[npt.NDArray[np.intp], float] | None:
    """Each value's index on a regular lattice and its step; None if the values are off one."""
    u = np.unique(v)
    if len(u) < 2:
        return None
    step = float(np.min(np.diff(u)))
    k = np.rint((v - u[0]) / step)
    if step <= 0.0 or float(np.max(np.abs(u[0] + k * step - v))) > 1e-6 * step:
        return None
    return k.astype(np.intp), step


def grid_nodes(
    P: FloatArray,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.intp], npt.NDArray[np.intp], float, float] | None:
    """A cloud's (x, y) lattice as an image of point indices: (node, i, j, dx, dy) with
    ``node[i[k], j[k]] == k`` and -1 where no point is; None where the points are not one per
    node of a regular grid (or the grid is far too sparse for an image)."""
    gx, gy = _lattice(P[:, 0]), _lattice(P[:, 1])
    if gx is None or gy is None:
        return None
    (i, dx), (j, dy) = gx, gy
    nx, ny = int(i.max()) + 1, int(j.max()) + 1
    if nx * ny > 64 * len(P):
        return None  # too sparse a grid for an image of indices
    node = np.full((nx, ny), -1, np.int64)
    node[i, j] = np.arange(len(P))
    if int(np.count_nonzero(node >= 0)) != len(P):
        return None  # two points on one node: not a height map
    return node, i, j, dx, dy
