"""Biopsies (a reference or a follow-up C-scan, its pose estimate and how far to trust it)
and a follow-up's comparison with its reference."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from pydantic import ConfigDict, Field, model_validator

from server.api.schemas.base import MAX_ID, Matrix4, Request, Response, Whole
from server.servo.params import Method
from server.store.models import BiopsyRole


class BiopsyAcquire(Request):
    """What to acquire: a reference (the default, also with no body) or a follow-up of one
    of the sample's references, at the pose the sample has now (no robot motion). A
    follow-up names its reference_biopsy_id; a reference has none."""

    # The model validator's rule, stated (JSON Schema 2020-12, which OpenAPI 3.1 speaks).
    model_config = ConfigDict(
        json_schema_extra={
            "if": {"properties": {"role": {"const": "follow-up"}}, "required": ["role"]},
            "then": {
                "required": ["reference_biopsy_id"],
                "properties": {"reference_biopsy_id": {"type": "integer"}},
            },
            "else": {"properties": {"reference_biopsy_id": {"type": "null"}}},
        }
    )

    role: BiopsyRole = Field(
        default=BiopsyRole.REFERENCE,
        description="'reference': a new target to reposition to later; 'follow-up': a "
        "C-scan compared with `reference_biopsy_id` (as a converged repositioning takes "
        "one when its `acquire_followup` is true)",
    )
    reference_biopsy_id: Annotated[Whole, Field(ge=1, le=MAX_ID)] | None = Field(
        default=None, description="for a follow-up (and only then): its reference biopsy"
    )
    method: Method = Field(
        default="pca+icp",
        description="for a follow-up: how its pose is estimated (a reference's is always "
        "PCA's, there being nothing yet to register onto)",
    )

    @model_validator(mode="after")
    def _reference_for_followup(self) -> BiopsyAcquire:
        followup = self.role is BiopsyRole.FOLLOW_UP
        if followup and self.reference_biopsy_id is None:
            raise ValueError(
                "a follow-up needs reference_biopsy_id: one of the sample's references"
            )
        if not followup and self.reference_biopsy_id is not None:
            raise ValueError("only a follow-up has a reference_biopsy_id; give role 'follow-up'")
        return self


class BiopsyQuality(Response):
    """How far the biopsy's pose estimate can be trusted (the figures of its estimate)."""

    model_config = ConfigDict(extra="allow")

    n_pca_points: int | None = Field(
        default=None,
        description="points the PCA estimate used: the segmented surface before the detail "
        "kept for ICP is added, so fewer than the biopsy's n_points (the one count of its "
        "stored cloud)",
    )
    eigenvalues_mm2: list[float | None] | None = Field(
        default=None, description="the cloud's covariance eigenvalues, decreasing"
    )
    eigen_ratios: list[float | None] | None = Field(
        default=None, description="λ1/λ2 and λ2/λ3: near 1, a PCA axis is not observable"
    )
    degenerate: bool | None = Field(default=None, description="two PCA axes are not observable")
    touches_fov_border: bool | None = Field(
        default=None, description="the cloud is cut off by the field of view"
    )
    icp_fitness: float | None = Field(
        default=None, description="share of the cloud matched in the reference (pca+icp)"
    )
    icp_rmse_mm: float | None = Field(default=None, description="RMS distance of ICP's matches")
    overlap_fraction: float | None = Field(
        default=None, description="share of the cloud kept by the scale fit's trimming"
    )
    scale_change_pct: float | None = Field(
        default=None, description="the sample's size change against its reference (%)"
    )
    surface_offset_um: float | None = Field(
        default=None,
        description="how far the sample's surface lies beneath its reference's along the "
        "normals, µm (> 0: a surface layer lost, < 0: gained; None where the view cannot "
        "tell)",
    )
    matched_reference_fraction: float | None = Field(
        default=None, description="share of the reference surface matched"
    )
    changed: bool | None = Field(
        default=None, description="the sample looks changed since its reference"
    )


class ReferenceQuality(Response):
    """A reference's surface against the sample's previous reference, checked once when it
    was acquired: far fewer points, or its surface in more pieces, than before is a warning
    (a dimmer session, the sample partly out of view) with a re-take offered."""

    ok: bool = Field(description="no warning (always true for the sample's first reference)")
    surface_points: int = Field(description="points in its surface cloud (n_points)")
    coverage_ratio: float | None = Field(
        description="surface_points over the previous reference's (under 0.7 is warned of); "
        "None for the sample's first reference"
    )
    fragments: int = Field(
        description="connected pieces of its surface seen from above (8-connected A-scans "
        "of the en-face mask, at least 4 each); 2 more than the previous reference's is "
        "warned of"
    )
    previous_biopsy_id: int | None = Field(
        description="the reference it was compared with (None: the sample's first)"
    )
    warning: str | None = Field(description="in words, with what to do; None when ok")


class Biopsy(Response):
    id: int
    sample_id: int
    role: BiopsyRole
    reference_biopsy_id: int | None = Field(description="for a follow-up: its reference")
    acquired_at: dt.datetime
    acquired_by: str
    T_oct_sample: Matrix4 = Field(
        description="the estimated sample pose in the oct frame (4x4, mm): PCA's for a "
        "reference, `pose_method`'s for a follow-up; an estimate, never the simulator's truth"
    )
    pose: list[float] = Field(
        description="the same estimated pose as table2.json's 6-vector: t (mm) then θu (deg)"
    )
    pose_method: str | None = Field(
        description="how the pose was estimated: 'pca' or 'pca+icp' (None: not recorded)"
    )
    robot_q: list[float] = Field(
        description="hexapod axes X, Y, Z (mm), U, V, W (deg) as the controller reported them"
    )
    n_points: int = Field(
        description="points in the biopsy's stored surface cloud (GET …/cloud.ply; the "
        "points a comparison counts): its one point count"
    )
    quality: BiopsyQuality
    device_settings: dict[str, Any] = Field(
        description="the scan's settings (FOV, voxel size, preset, drivers, the pose "
        "method); its segmentation parameters at GET /biopsies/{id}/segmentation"
    )
    reference_quality: ReferenceQuality | None = Field(
        default=None,
        description="a reference's surface against the sample's previous reference, checked "
        "at acquisition (None: a follow-up, or a reference stored before the check)",
    )
    volume_sha256: str
    cloud_sha256: str
    rig_id: str = Field(description="the rig it was acquired on")
    workspace_warning: str | None = Field(
        default=None,
        description="only in the answer to an acquisition: in words, when the robot stood near "
        "a travel limit (how much room is left for repositioning, what to do); else null",
    )


class DistanceStats(Response):
    n_points: int
    mean_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    within_20um_fraction: float = Field(description="share of points within 20 µm")
    histogram_edges_mm: list[float]
    histogram_counts: list[int]


class Comparison(Response):
    """A follow-up biopsy against its reference."""

    biopsy_id: int
    reference_biopsy_id: int
    residual_error: list[float] = Field(
        description="reference − follow-up pose, the paper's sign: t (mm) then θu (deg)"
    )
    residual_translation_mm: float
    residual_rotation_deg: float
    distances: DistanceStats = Field(
        description="distance of each follow-up point to the nearest reference point"
    )
    colour_scale_mm: float = Field(
        description="the distance drawn yellow, the top of the viridis scale (purple: 0) "
        "wherever the follow-up is coloured by distance: the PLY, the 3D view, the viewer's "
        "map; the 95th percentile of the distances, at least 0.020 mm"
    )
    cloud_url: str = Field(description="the follow-up cloud coloured by distance (PLY)")
