"""Whether a window of the reference's grid carries the evidence of a full scan, so that it may
be the verdict's last scan (issue 27: the full scan was 2.37 s of the flies' 7.4 s).

The full field shows what a window would not: a part of the sample beyond the window, other
material in view, a sample that moved on its mount. A window within tolerance is taken for the
verdict only where each of those is ruled out on other evidence (else the full scan is taken,
as before):

- **the whole sample as the reference saw it is inside**: the reference's cloud, mapped by the
  window's estimate, and the window's own cloud lie ``clear_mm`` or more inside its border
  (a cut part, thin legs the current cloud lost included);
- **no material outside the window**: the run's last full-field look (coarse or full pattern,
  used, matched to ``verdict_share``) has its cloud, carried with the sample to the window's
  estimate, inside the window by ``clear_mm`` as well (what it saw lies where the window looked);
- **the sample not moved on its mount**: the sample's pose on the platform (the hand-eye
  estimate times the hexapod's pose) read from that look and from the window agree within
  ``mount_t_mm`` / ``mount_r_deg``; the hand-eye error of 1° / 0.2 mm moves that reading by
  ~2 % of the motion between them (0.1° and 20 µm over the flies' 5°), a coarse estimate
  scatters 10-20 µm / 0.02°;
- **an unseen layer is looked for**: where the reference's platform offset is known, the
  window read the platform's plate (``platform_shift_um``), so that ``judge.unseen_layer``
  ran on it as on a full scan.

The match share, coverage and ICP fitness a verdict needs (``verify.scan_problem``), a cover
seen earlier and lost, and the bound's scans are judged on windows as on full scans already.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from server.devices.presets import RegionPattern
from server.estimation.estimator import PoseEstimate
from server.estimation.icp import ReferenceModel
from server.geometry.transforms import FloatArray, apply_T, invert_T, pose_error

__all__ = ["FieldLook", "WholeViewParams", "field_look", "window_problem"]

#: Points of a cloud kept for the checks (every k-th beyond this): its extent is what counts.
_MAX_POINTS = 4000


@dataclasses.dataclass(frozen=True)
class WholeViewParams:
    """How far inside a window the sample must lie, and how well two looks must agree."""

    clear_mm: float = 0.1
    """Clearance of every cloud from the window's border (the window's margin is 0.4 mm)."""
    mount_t_mm: float = 0.05
    """The sample's pose on the platform may differ this much between the look and the window…"""
    mount_r_deg: float = 0.5
    """… and this much in rotation."""
    min_share: float = 0.9
    """The full-field look's match share at least this (``VerifyParams.verdict_share``)."""


@dataclasses.dataclass(frozen=True)
class FieldLook:
    """The run's last used full-field scan, as the checks need it."""

    cloud_sample_mm: FloatArray
    """Its cloud in the sample's frame (carried with the sample)."""
    T_platform_sample: FloatArray | None
    """The sample's pose on the platform it read (None: the hexapod's pose unknown)."""
    share: float | None
    """Its match share (None: no reference surface to match)."""
    touches_border: bool
    """Its cloud touched the field of view's border."""


def _sub(points_mm: npt.ArrayLike) -> FloatArray:
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    return P[:: max(1, len(P) // _MAX_POINTS)]


def _on_platform(T_oct_platform: FloatArray | None, T_oct_sample: FloatArray) -> FloatArray | None:
    return None if T_oct_platform is None else invert_T(T_oct_platform) @ T_oct_sample


def field_look(estimate: PoseEstimate, *, T_oct_platform: FloatArray | None) -> FieldLook:
    """What a used full-field scan leaves for a later window's verdict."""
    T = estimate.T_oct_sample
    q = estimate.quality
    return FieldLook(
        cloud_sample_mm=apply_T(invert_T(T), _sub(estimate.points_mm)),
        T_platform_sample=_on_platform(T_oct_platform, T),
        share=q.match_share,
        touches_border=q.touches_fov_border,
    )


def _outside_mm(points_mm: FloatArray, window: RegionPattern) -> float:
    """How far the farthest point lies beyond the window's border shrunk by nothing (> 0:
    outside; ≤ 0: its clearance, negated)."""
    if len(points_mm) == 0:
        return -math.inf
    lo = np.asarray(window.origin_mm, dtype=np.float64)
    hi = lo + np.asarray(window.fov_mm[:2], dtype=np.float64)
    xy = points_mm[:, :2]
    return float(np.max(np.maximum(lo - xy, xy - hi)))


def window_problem(
    estimate: PoseEstimate,
    *,
    window: RegionPattern,
    reference: ReferenceModel | None,
    field: FieldLook | None,
    T_oct_platform: FloatArray | None,
    params: WholeViewParams = WholeViewParams(),
) -> str | None:
    """Why this window (used, within tolerance) cannot stand for a full scan in the verdict,
    in words (None: it carries the same evidence; the module's docstring)."""
    if reference is None:
        return "no reference cloud to place the sample in the window"
    T = estimate.T_oct_sample
    c = params.clear_mm
    mapped = apply_T(T @ invert_T(reference.T_oct_sample), _sub(reference.points_mm))
    if _outside_mm(mapped, window) > -c:
        return "the reference's sample reaches within the window's margin"
    if _outside_mm(_sub(estimate.points_mm), window) > -c:
        return "the window's cloud reaches within its margin"
    if reference.platform_offset_um is not None and estimate.quality.platform_shift_um is None:
        return "the window did not read the platform's plate (an unseen layer not looked for)"
    if field is None:
        return "no full-field look in this run"
    if field.touches_border or field.share is None or field.share < params.min_share:
        return "the full-field look matched too little of the reference or touched the border"
    if _outside_mm(apply_T(T, field.cloud_sample_mm), window) > -c:
        return "the full-field look saw material beyond the window"
    on_platform = _on_platform(T_oct_platform, T)
    if field.T_platform_sample is None or on_platform is None:
        return "the sample's pose on the platform is unknown"
    e = pose_error(field.T_platform_sample, on_platform)
    moved_mm, turned_deg = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
    if moved_mm > params.mount_t_mm or turned_deg > params.mount_r_deg:
        return (
            f"the sample moved on its mount since the full-field look "
            f"({moved_mm * 1000:.0f} µm, {turned_deg:.2f}°)"
        )
    return None
