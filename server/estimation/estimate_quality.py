"""The figures a pose estimate carries (``PoseQuality``) from its stages: the PCA frame's
conditioning, ICP's fit and its change readings (size, layer, deformation), and the match
check against the reference: what ``PoseEstimator`` reports beside each pose."""

from __future__ import annotations

import math
from typing import TypedDict

import numpy as np

from server.estimation.artefacts import table_excess_um
from server.estimation.icp import IcpResult
from server.estimation.quality import (
    CHANGED_MAX_OFFSET_UM,
    CHANGED_MAX_SCALE_PCT,
    CHANGED_MIN_MATCHED,
    DEFORMED_MIN_UM,
    PoseQuality,
    offset_changed,
)
from server.estimation.verify import MatchFigures
from server.geometry.pca import PcaFrame
from server.geometry.transforms import FloatArray

__all__ = ["ChangeFigures", "change_figures", "no_pose", "pose_quality"]


class ChangeFigures(TypedDict, total=False):
    """``PoseQuality``'s figures of the scale fit (none for ``method="pca"``)."""

    overlap_fraction: float | None
    scale_change_pct: float | None
    scale_change_axes_pct: tuple[float, float, float] | None
    scale_held: str | None
    surface_offset_um: float | None
    surface_offset_std_um: float | None
    matched_reference_fraction: float | None
    deformation_um: float | None
    changed: bool
    fits_change: bool


def change_figures(res: IcpResult | None, *, table_um: float | None = None) -> ChangeFigures:
    """The scale fit's figures and the ``changed`` flag of ``PoseQuality``; ``table_um``: the
    table's motion the scan's plate read (``ArtefactReport.table_um``), in the surface
    offset's standard error (``_offset_std_um``)."""
    if res is None:
        return {}
    matched, scale = res.matched_reference_fraction, res.scale_change_pct
    offset, axes = res.surface_offset_um, res.scale_change_axes_pct
    offset_std = _offset_std_um(res.surface_offset_std_um, table_um)
    others = (
        (matched is not None and matched < CHANGED_MIN_MATCHED)
        or (scale is not None and abs(scale) > CHANGED_MAX_SCALE_PCT)
        or (axes is not None and max(abs(a) for a in axes) > CHANGED_MAX_SCALE_PCT)
        or (res.deformation_um is not None and res.deformation_um > DEFORMED_MIN_UM)
    )
    changed = others or offset_changed(offset, offset_std)
    # The steps' damping: a fit that moves the pose with change terms beyond their sizes,
    # significant or not (its scatter then rides on the estimate), never the words' rule.
    fits_change = others or (offset is not None and abs(offset) > CHANGED_MAX_OFFSET_UM)
    return {
        "overlap_fraction": res.overlap_fraction,
        "scale_change_pct": scale,
        "scale_change_axes_pct": axes,
        "scale_held": res.scale_held,
        "surface_offset_um": res.surface_offset_um,
        "surface_offset_std_um": offset_std,
        "matched_reference_fraction": matched,
        "deformation_um": res.deformation_um,
        "changed": bool(changed),
        "fits_change": bool(fits_change),
    }


def no_pose(points_mm: FloatArray, *, touches_fov_border: bool) -> tuple[FloatArray, PoseQuality]:
    """The pose (all NaN) and quality of a cloud of fewer than 4 points: no PCA frame."""
    nan = np.full(3, np.nan)
    quality = PoseQuality(
        n_points=len(points_mm),
        eigenvalues_mm2=nan,
        eigen_ratios=nan[:2],
        degenerate=True,
        touches_fov_border=touches_fov_border,
        icp_fitness=None,
        icp_rmse_mm=None,
    )
    return np.full((4, 4), np.nan), quality


def _offset_std_um(std_um: float | None, table_um: float | None) -> float | None:
    """The surface offset's standard error with the table's motion beyond a still table's
    (in quadrature): the plate takes the axial motion off each B-scan, but its part over the
    whole scan and the motion sideways, as large as it, blur the surface along its normals
    (a fly under 8 µm rms of table vibration read its surface 5-8 µm above or beneath the
    reference's, ±1 µm by its fit's residuals, and was called changed)."""
    excess = table_excess_um(table_um)
    return std_um if std_um is None or excess <= 0.0 else math.hypot(std_um, excess)


def pose_quality(
    frame: PcaFrame,
    *,
    degenerate: bool,
    touches_fov_border: bool,
    res: IcpResult | None,
    match: MatchFigures | None,
    table_um: float | None = None,
) -> PoseQuality:
    """How far the estimate can be trusted: the PCA frame's conditioning, ICP's fit and its
    scale fit's figures (``pca+icp``; ``table_um``: ``change_figures``'), and the match
    check's (with a reference)."""
    return PoseQuality(
        n_points=frame.n_points,
        eigenvalues_mm2=frame.eigenvalues_mm2,
        eigen_ratios=frame.eigen_ratios,
        degenerate=degenerate,
        touches_fov_border=touches_fov_border,
        icp_fitness=None if res is None else res.fitness,
        icp_rmse_mm=None if res is None else res.inlier_rmse_mm,
        **change_figures(res, table_um=table_um),
        match_share=None if match is None else match.match_share,
        reference_coverage=None if match is None else match.coverage,
        matched=match is None or match.matched,
        pose_std=None if match is None or res is None else match.pose_std,
        pose_cov=None if match is None or res is None else match.pose_cov,
    )
