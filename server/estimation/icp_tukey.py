"""Tukey's k of each ICP scale (issues 9 and 11): the coarse scales' fixed share of their
correspondence distance; at the finest, robust sigmas of its residuals within a floor
(``IcpParams.fine_tukey_mm``, ``fine_tukey_sigmas``: why, measured, is there).

The fast path's kernel reads the sigma off its own first matching (``icp_fine._sigma_k``);
``sigma_k`` here gives the same k for an Open3D cloud (the full path, a reference off a
grid), from the same matches of the same points."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from server.estimation.icp_params import IcpParams
from server.geometry.transforms import FloatArray

SIGMA_POINTS = 1500
"""Source points (every k-th) the finest scale's residual sigma is measured on."""


@dataclasses.dataclass(frozen=True)
class Tukey:
    """Tukey's k of one ICP scale: ``k``; or, where ``sigmas`` > 0 (the finest scale), that
    many robust sigmas of its residuals where it starts, within ``floor`` and ``k``."""

    k: float
    floor: float = 0.0
    sigmas: float = 0.0
    stride: int = 1
    """Every ``stride``-th source point's residual counts (a sigma needs no more)."""


def tukey_rule(n_source: int, dist: float, params: IcpParams) -> Tukey:
    """The rule of a scale with correspondence distance ``dist`` for ``n_source`` points:
    ``tukey_fraction`` of the distance at a coarse scale; at the finest,
    ``fine_tukey_sigmas`` robust sigmas between ``fine_tukey_mm`` and that."""
    wide = params.tukey_fraction * dist
    if dist > params.max_correspondence_mm[-1]:
        return Tukey(wide)
    if params.fine_tukey_sigmas <= 0.0:
        return Tukey(params.fine_tukey_mm)
    stride = max(1, n_source // SIGMA_POINTS)
    return Tukey(wide, params.fine_tukey_mm, params.fine_tukey_sigmas, stride)


def sigma_k(target: o3d.geometry.PointCloud, X: FloatArray, rule: Tukey, dist: float) -> float:
    """``rule``'s k for the points ``X`` (moved by the start) onto an Open3D cloud: the same
    matches and spread as ``icp_fine``'s kernel takes off its first matching."""
    Q, N = np.asarray(target.points), np.asarray(target.normals)
    Y = X[:: rule.stride]
    d, j = cKDTree(Q).query(Y, k=1, distance_upper_bound=dist)
    ok = d < dist  # as Open3D's hybrid search: within the distance, strictly
    if np.count_nonzero(ok) < 16:
        return rule.k
    r = np.abs(np.einsum("ij,ij->i", Y[ok] - Q[j[ok]], N[j[ok]]))
    return min(rule.k, max(rule.floor, rule.sigmas * 1.4826 * float(np.median(r))))
