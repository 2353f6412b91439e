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

from server.estimation.fast.nearest import CellIndex
from server.estimation.fast.neighbourhood import neighbour_sums
from server.estimation.icp import IcpResult, ReferenceModel, SourceClouds
from server.geometry.transforms import FloatArray, apply_T


@dataclasses.dataclass(frozen=True)
class DeformationParams:
    """How the residual map is read."""

    radius_mm: float = 0.3
    """The neighbourhood of a local mean: well below a tissue deformation's correlation
    length (~1 mm), well above the A-scan spacing (tens of µm), so that it holds enough
    points to average the noise out."""
    max_centres: int = 200
    """Neighbourhoods sampled (evenly over the matched points)."""
    max_points: int = 1500
    """Matched points read at most (evenly: a dense view's are many more than the noise
    needs averaging over; the cost grows with their count times each neighbourhood's)."""
    min_neighbours: int = 12
    """Fewer matched points in a neighbourhood: left out (an edge, a cut face)."""
    max_distance_mm: float = 0.1
    """A point farther than this from the reference surface is no match (a cut, a lost
    part): left out of the map."""
    trim_sigmas: float = 3.0
    """Residuals beyond this many robust sigmas (MAD) left out: outliers, not a field."""


def point_residuals_mm(
    Y_mm: FloatArray, ref_points_mm: FloatArray, ref_normals: FloatArray, index: cKDTree | CellIndex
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
    Y_mm: FloatArray, ref_points_mm: FloatArray, ref_normals: FloatArray, index: cKDTree | CellIndex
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
    if len(r) > p.max_points:
        every = np.linspace(0, len(r) - 1, p.max_points).astype(int)
        Y, r = Y[every], r[every]
    if len(r) < 4 * p.min_neighbours:
        return None
    centres = Y[np.linspace(0, len(Y) - 1, min(p.max_centres, len(Y))).astype(int)]
    # Each centre's neighbours' count and sums in one pass (``fast.neighbourhood``).
    n, s1, s2 = neighbour_sums(centres, Y, r, radius_mm=p.radius_mm)
    ok = n >= p.min_neighbours
    if not np.any(ok):
        return None
    n, s1, s2 = n[ok], s1[ok], s2[ok]
    mean = s1 / n
    var = (s2 - n * mean**2) / (n - 1.0)  # the neighbourhood's sample variance
    signal = float(np.mean(mean**2 - var / n))
    return 1000.0 * math.sqrt(max(signal, 0.0))


def with_deformation(reference: ReferenceModel, source: SourceClouds, res: IcpResult) -> IcpResult:
    """``res`` with the smooth part of its fit's residual map (``deformation``): what a
    deformation leaves that no rigid fit, size or layer takes out."""
    T = res.T_ref_cur if res.T_fit_ref_cur is None else res.T_fit_ref_cur
    Y = apply_T(T, np.asarray(source.fine.points))
    ref = reference.cloud_coarse
    # The cell grid of the coarse cloud (``nearest``: the same nearest points as its KD-tree,
    # in about a third of the time on the fly's 5 500 fine points).
    deformation = surface_deformation_um(
        Y, np.asarray(ref.points), np.asarray(ref.normals), reference.coarse_index
    )
    return dataclasses.replace(res, deformation_um=deformation)
