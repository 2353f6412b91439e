"""What a run is given and what it gives back: the ``Reference`` it servoes to, each
iteration's ``IterationRecord`` (the job's trace) and the run's ``ServoResult``."""

from __future__ import annotations

import dataclasses
from typing import Any

from server.devices.interfaces import Volume
from server.estimation.estimator import PoseEstimate, PoseEstimator
from server.geometry.transforms import FloatArray
from server.servo.bound import EndBound
from server.servo.cover_tilt import CoverTilt
from server.servo.params import JobState
from server.servo.reach import Replacement

__all__ = ["IterationRecord", "Reference", "ServoResult"]


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """What one iteration saw and did (the job's trace)."""

    iteration: int
    time_s: float
    """Compute wall seconds since the loop started."""
    rig_time_s: float
    """Rig seconds since the loop started, at the end of the iteration (its acquisition,
    estimate and control, move and settling included)."""
    T_oct_sample: FloatArray
    """Estimated sample pose (4x4, mm); for a scan that matched nothing (``failed_scan``) the
    cloud's own PCA frame: what it saw, not a pose of the sample."""
    error: FloatArray
    """Feature error with the paper's sign, reference − current (mm x3, deg x3)."""
    v_c: FloatArray
    """The paper's equivalent scanner twist (mm/s x3, deg/s x3) in the oct frame (Fig. 9)."""
    sample_twist: FloatArray
    """Commanded sample twist (v_o mm/s, ω_o deg/s) in the oct frame, before saturation."""
    move_translation_mm: FloatArray
    """Pivot displacement commanded to the hexapod, base frame (zero on the last iteration)."""
    move_rotation_deg: FloatArray
    """Rotation commanded about the pivot, base frame (θu, deg)."""
    step_scale: float
    """Factor (≤ 1) applied to the step by velocity saturation and workspace clipping."""
    robot_q: FloatArray
    """Hexapod axis positions before the move (X Y Z mm, U V W deg)."""
    n_points: int
    """Surface points kept from this C-scan (the cloud a biopsy would store: its n_points)."""
    touches_fov_border: bool
    timings_s: dict[str, float]
    """Stage timings: acquire, the estimator's stages, control, move."""
    innovation_mm: float = 0.0
    """Distance of the estimated centroid from where the last step should have put it."""
    innovation_deg: float = 0.0
    """Angle between the estimated orientation and its prediction."""
    rejected: bool = False
    """The estimate lay beyond what the step and the measured noise explain: not servoed to
    (no move, not counted for convergence); the volume is taken again."""
    reanchored: bool = False
    """Accepted off its prediction: the rejected estimates before it agreed with it."""
    icp_fitness: float | None = None
    """The estimate's registration (``PoseQuality``; None for ``pca``): ICP's fitness,"""
    icp_rmse_mm: float | None = None
    """its residual,"""
    overlap_fraction: float | None = None
    """the share of the current cloud kept by the trimmed scale fit,"""
    scale_change_pct: float | None = None
    """the sample's size change against the reference (%),"""
    surface_offset_um: float | None = None
    """how far its surface lies beneath the reference's (µm: a layer lost),"""
    matched_reference_fraction: float | None = None
    """the share of the reference surface matched,"""
    changed: bool = False
    """and whether the sample looks changed since its reference."""
    pattern: str | None = None
    """The scan pattern of this iteration's C-scan (``strategy="fast"``; None: the
    scanner's configured grid)."""
    bringing_in: bool = False
    """The sample touched the field of view's border: a translation toward the reference
    brought it in (``fast``), not judged for convergence."""
    n_pca_points: int | None = None
    """Of ``n_points``, those the PCA estimate used (without the detail kept for ICP)."""
    match_share: float | None = None
    """The share of the cloud on the reference's surface, mapped by the estimate (``verify``),"""
    reference_coverage: float | None = None
    """and the share of the reference seen again."""
    failed_scan: bool = False
    """The scan matched nothing of the reference, or too little for a verdict near it (or
    touching the field of view's border there): not used (no move, not judged), taken again;
    ``max_rejections`` in a row fail the job."""
    pose_std: FloatArray | None = None
    """(6,) the estimate's std per axis: translation (mm x3) and rotation (θu, deg x3), oct
    frame (``PoseQuality.pose_std``; None for ``pca``)."""
    pose_cov: FloatArray | None = None
    """(6, 6) its whole covariance (``PoseQuality.pose_cov``): the bound's held parts."""
    artefacts: dict[str, Any] | None = None
    """What the C-scan showed besides the sample and what was done (``ArtefactReport``'s
    fields, with its ``words``; None: nothing but the zero-delay mask)."""
    site_tre_estimate_um: float | None = None
    """With a marked site: the estimate's predicted TRE there, µm (``PoseQuality``)."""
    table_um: float | None = None
    """The table's axial motion the scan's plate showed (rms µm, ``ArtefactReport.table_um``;
    None: no plate read): the bound's floor for what it leaves (``trace_bound``)."""


@dataclasses.dataclass(frozen=True)
class ServoResult:
    """How a run ended, and what it saw."""

    state: JobState
    reason: str
    """Why it ended so, in words."""
    iterations: int
    final_error: FloatArray | None
    """Last feature error (paper's sign, mm and deg)."""
    final_estimate: PoseEstimate | None
    """The last estimate, accepted or not."""
    followup_volume: Volume | None
    """The follow-up C-scan of a converged run (``acquire_followup``), and"""
    followup_estimate: PoseEstimate | None
    """its estimate."""
    records: list[IterationRecord]
    wall_s: float
    """Compute wall seconds of the whole run."""
    rig_time_s: float = 0.0
    """Rig seconds of the whole run, the follow-up acquisition included."""
    replacement: Replacement | None = None
    """A failed run's sample beyond the robot's reach: what a person should do to it."""
    cover_tilt: CoverTilt | None = None
    """A failed run whose sample a cover's reflection blanked: how a person tilts the cover."""
    bound: EndBound | None = None
    """The final error estimate and its 95 % bound from the last scans (``settle``; None:
    too few scans to say)."""

    @classmethod
    def unstarted(cls, reason: str, *, wall_s: float, rig_time_s: float) -> ServoResult:
        """A run that failed before its first scan."""
        return cls(
            state=JobState.FAILED,
            reason=reason,
            iterations=0,
            final_error=None,
            final_estimate=None,
            followup_volume=None,
            followup_estimate=None,
            records=[],
            wall_s=wall_s,
            rig_time_s=rig_time_s,
        )


@dataclasses.dataclass(frozen=True)
class Reference:
    """What the loop servoes to: the reference biopsy's pose and, for ICP, its model."""

    T_oct_sample: FloatArray
    estimator: PoseEstimator
    """Configured for the reference (method, segmentation parameters, reference cloud)."""
    n_points: int | None = None
    """Points of the reference's segmented cloud (to tell a lost sample)."""
