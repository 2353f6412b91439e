"""How far a sample deformed since its reference, read from the rigid fit's residual map
(issue 23): a deformed sample's surface no longer lies on the reference's once fitted, by
an amount that varies smoothly over it, while the scanner's noise varies from point to
point. ``correlated_residual_um`` measures the smooth part: the rms of the residual's local
mean over neighbourhoods of ``radius_mm``, less what the noise alone leaves in such a mean
(its variance over the neighbourhood's count), so that the noise floor reads ~0."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from server.geometry.transforms import FloatArray


@dataclasses.dataclass(frozen=True)
class DeformationParams:
    """How the residual map is read."""

    radius_mm: float = 0.3
    """The neighbourhood of a local mean: well below a tissue deformation's correlation
    length (~1 mm), well above the A-scan spacing (tens of µm), so that it holds enough
    points to average the noise out."""
    max_centres: int = 400
    """Neighbourhoods sampled (evenly over the matched points)."""
    min_neighbours: int = 12
    """Fewer matched points in a neighbourhood: left out (an edge, a cut face)."""
    max_distance_mm: float = 0.1
    """A point farther than this from the reference surface is no match (a cut, a lost
    part): left out of the map."""
    trim_sigmas: float = 3.0
    """Residuals beyond this many robust sigmas (MAD) left out: outliers, not a field."""


def point_residuals_mm(
    Y_mm: FloatArray, ref_points_mm: FloatArray, ref_normals: FloatArray, index: cKDTree
) -> tuple[FloatArray, FloatArray]:
    """(kept points, their point-to-plane residuals) of the fitted points ``Y_mm`` (in the
    reference's frame) against the nearest reference point's tangent plane; points with no
    reference point within ``DeformationParams.max_distance_mm`` are dropped."""
    p = DeformationParams()
    d, j = index.query(Y_mm, k=1, distance_upper_bound=p.max_distance_mm)
    near = np.isfinite(d)
    Y, j = Y_mm[near], j[near]
    r = np.einsum("ij,ij->i", Y - ref_points_mm[j], ref_normals[j])
    return Y, r


def surface_deformation_um(
    Y_mm: FloatArray, ref_points_mm: FloatArray, ref_normals: FloatArray, index: cKDTree
) -> float | None:
    """The smooth part of the residual map of the fitted points ``Y_mm`` (the reference's
    frame) against the reference surface, µm rms (``correlated_residual_um``)."""
    Y, r = point_residuals_mm(Y_mm, ref_points_mm, ref_normals, index)
    return correlated_residual_um(Y, r)


def correlated_residual_um(
    Y_mm: FloatArray, residual_mm: FloatArray, params: DeformationParams | None = None
) -> float | None:
    """The smooth part of a residual map, µm rms (None: too few points to tell): at
    ``max_centres`` points, the residual's local mean within ``radius_mm`` squared, less the
    neighbourhood's variance over its count (what iid noise alone leaves), averaged; its
    square root. Its mean over the surface is taken out first (a layer lost reads as an
    offset, not a deformation)."""
    p = DeformationParams() if params is None else params
    if len(residual_mm) < 4 * p.min_neighbours:
        return None
    r = residual_mm - np.median(residual_mm)
    sigma = 1.4826 * float(np.median(np.abs(r)))
    keep = np.abs(r) <= p.trim_sigmas * max(sigma, 1e-6)
    Y, r = Y_mm[keep], r[keep] - float(np.mean(r[keep]))
    if len(r) < 4 * p.min_neighbours:
        return None
    tree = cKDTree(Y)
    centres = Y[np.linspace(0, len(Y) - 1, min(p.max_centres, len(Y))).astype(int)]
    signal: list[float] = []
    for nb in tree.query_ball_point(centres, r=p.radius_mm):
        if len(nb) < p.min_neighbours:
            continue
        v = r[nb]
        signal.append(float(np.mean(v)) ** 2 - float(np.var(v, ddof=1)) / len(v))
    if not signal:
        return None
    return 1000.0 * math.sqrt(max(float(np.mean(signal)), 0.0))
