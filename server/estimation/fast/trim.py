"""The passes that the scale fits' one-pass kernels share (``fast.icp_scale``,
``fast.icp_aniso``): the matched correspondences' point-to-plane residuals, and the trimmed,
Tukey-weighted pass after them: as their numpy oracles (``icp_scale._equations``,
``icp_aniso._equations``), the correspondences within ``trim`` robust sigmas (MAD) kept and
weighted by Tukey's biweight within it.

Numba's cache knows a kernel by its own file's stamp: a change here must touch both kernels'
files too, and ``scale_loops``'s, or their cached builds keep the old code (the project's
brief)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available

FloatArray = npt.NDArray[np.float64]


def matches(
    Y: FloatArray, d: FloatArray, j: Any, Q: FloatArray, N: FloatArray, offset: float
) -> tuple[Any, int, FloatArray]:
    """(the source rows with a match (``d`` finite), how many, their residuals
    n . (y - q) + ``offset``): ``Y``'s rows matched to ``Q[j]``, normals ``N[j]``."""
    m = Y.shape[0]
    near = np.empty(m, np.int64)
    cnt = 0
    for i in range(m):
        if math.isfinite(d[i]):
            near[cnt] = i
            cnt += 1
    r = np.empty(cnt)
    for k in range(cnt):
        i = near[k]
        q = j[i]
        r[k] = (
            (Y[i, 0] - Q[q, 0]) * N[q, 0]
            + (Y[i, 1] - Q[q, 1]) * N[q, 1]
            + (Y[i, 2] - Q[q, 2]) * N[q, 2]
            + offset
        )
    return near, cnt, r


def centroid(Y: FloatArray, rows: Any, count: int) -> FloatArray:
    """The mean of ``Y[rows[:count]]`` (count > 0)."""
    g = np.zeros(3)
    for k in range(count):
        for a in range(3):
            g[a] += Y[rows[k], a]
    g /= count
    return g


def trimmed(
    Y: FloatArray, near: Any, r: FloatArray, cnt: int, trim: float, min_sigma: float
) -> tuple[Any, FloatArray, FloatArray, int, float, FloatArray]:
    """(kept source indices, their residuals, Tukey weights, how many kept, their rms
    residual, the weighted centroid of their points) of the ``cnt`` matches ``near[:cnt]``
    (rows of ``Y``) with residuals ``r``: those within ``trim`` robust sigmas (at least
    ``min_sigma``). Fewer than 10 kept: no weights (none) and a zero centroid."""
    sigma = max(1.4826 * np.median(np.abs(r[:cnt])), min_sigma)
    limit = trim * sigma
    kept = np.empty(cnt, np.int64)
    rk = np.empty(cnt)
    nk = 0
    sq = 0.0
    for k in range(cnt):
        if abs(r[k]) <= limit:
            kept[nk] = near[k]
            rk[nk] = r[k]
            sq += r[k] * r[k]
            nk += 1
    rmse = math.sqrt(sq / nk) if nk > 0 else math.nan
    c = np.zeros(3)
    if nk < 10:
        return kept, rk, np.empty(0), nk, rmse, c
    w = np.empty(nk)
    wsum = 0.0
    for k in range(nk):
        e = rk[k] / limit
        w[k] = (1.0 - e * e) ** 2  # Tukey within the trim
        wsum += w[k]
        for a in range(3):
            c[a] += w[k] * Y[kept[k], a]
    c /= wsum
    return kept, rk, w, nk, rmse, c


if available:
    import numba

    matches = numba.njit(nogil=True, cache=True)(matches)
    centroid = numba.njit(nogil=True, cache=True)(centroid)
    trimmed = numba.njit(nogil=True, cache=True)(trimmed)
