"""What a person does where a cover's reflection blanks the sample: tilt the cover (issue 21).

A coverslip, a glass lid or a liquid's surface within ~1.3° of facing the beam reflects its
light straight back into the fibre: it clips the camera in the A-scans beneath it, and its
streak buries the sample's surface (the ant under a level coverslip: 0.3 dB over the streak's
median). No estimate can see through that, so the job ends at the scan that shows it (too few
points), and its remedy is a ``CoverTilt``: tilt the cover by 2-3° against the beam (its
reflection then misses the fibre, 23 dB weaker at 2.5°, and its faces still show, so that the
refraction beneath it is corrected), keep it so, and start again; the robot does the rest. A
person does it by hand, as they put back a sample beyond the robot's reach
(``reach.Replacement``); the demo's simulated operator follows it (``bench.operator``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np

from server.estimation.artefacts import NEAR_TOP_MM, UNBLANK_TILT_DEG, Interface, unblank_words
from server.estimation.estimator import PoseEstimate
from server.geometry.transforms import FloatArray

__all__ = [
    "MAX_FURTHER_TILT_DEG",
    "MIN_FURTHER_TILT_DEG",
    "CoverKind",
    "CoverTilt",
    "buried_words",
    "clipping_cover_tilt",
    "cover_tilt",
    "lost_cover_tilt",
    "tilt_for_reference",
]

#: The largest further tilt against the platform a remedy asks of a coverslip (deg).
MAX_FURTHER_TILT_DEG = 25.0
#: A further tilt under this (deg, twice a hand's error) is not asked: the coverslip is set
#: for the reference already, and was lost where the run took the sample away from it.
MIN_FURTHER_TILT_DEG = 1.0

#: The covers over the sample whose face can blank it (a dish's bottom lies beneath it).
CoverKind = Literal["coverslip", "liquid"]


@dataclasses.dataclass(frozen=True)
class CoverTilt:
    """Tilt the cover over the sample so that its reflection misses the fibre."""

    cover: CoverKind
    """What the scan saw over the sample: a coverslip (or a glass lid), or a liquid's surface."""
    tilt_deg: float
    """The tilt to give it against the beam (deg), in any direction."""
    seen_tilt_deg: float
    """Its tilt from the scanner's lateral plane as the scan saw it (deg)."""
    depth_mm: float
    """Its face's depth at the field's centre, as seen (mm from the top of the range)."""
    saturated: float
    """The share of its A-scans whose face clipped the camera."""
    blanked: float
    """The share of its A-scans with nothing found beneath it."""
    kind: Literal["tilt_cover"] = "tilt_cover"
    """What the remedy is (beside ``replace_sample`` and ``home_robot``)."""
    further_tilt_deg: float | None = None
    """Where a coverslip rides on a platform the robot turns: the tilt to give it further
    against the platform's top, about the platform's y axis (deg, right-handed, the hexapod's
    frame), that leaves it ``tilt_deg`` off the beam at the reference pose, where the scans
    that carry the verdict are taken (None: tilt it by ``tilt_deg`` against the beam, in any
    direction)."""
    reference_beam_deg: float | None = None
    """The coverslip's angle to the beam at the reference pose once set so (deg, predicted by
    the hand-eye estimate and the pose still to go)."""

    @property
    def why(self) -> str:
        """What the cover does, in words."""
        what = "a coverslip or glass lid" if self.cover == "coverslip" else "a liquid's surface"
        if self.further_tilt_deg is not None:
            return (
                f"{what} over the sample, seen earlier at {self.depth_mm:.2f} mm depth, no longer "
                "shows as the robot turns the sample toward its reference pose (beyond ~3.5° "
                "off the beam its faces reflect past the scanner), so near the reference the "
                "depths beneath it would go uncorrected for its refraction"
            )
        return (
            f"{what} over the sample, {self.depth_mm:.2f} mm deep and within "
            f"{max(self.seen_tilt_deg, 0.1):.1f}° of facing the beam, clips the camera in "
            f"{100 * self.saturated:.0f} % of its A-scans and blanks what lies beneath it (nothing "
            f"found beneath in {100 * self.blanked:.0f} %)"
        )

    def words(self) -> str:
        """The person's instruction, one sentence."""
        if self.further_tilt_deg is not None:
            p = self.further_tilt_deg
            shim_mm = 22.0 * math.tan(math.radians(abs(p)))
            return (
                f"tilt the coverslip a further {p:+.1f}° against the platform's top, about the "
                f"platform's y axis (its {'-' if p > 0 else '+'}x edge about {shim_mm:.1f} mm "
                "higher, for a 22 mm coverslip), so that it lies "
                f"{self.reference_beam_deg or self.tilt_deg:.1f}° off the beam where the robot "
                "takes the sample (its faces then show in the scans that carry the verdict), "
                "then start again"
            )
        return f"{unblank_words(self.cover, tilt_deg=self.tilt_deg)}, then start again"

    def reason(self) -> str:
        """Why the job ends, short: the words the ``too few points`` end gives in brackets
        (what the scan showed follows, with the instruction: ``with_artefacts``)."""
        what = "coverslip" if self.cover == "coverslip" else "liquid's surface"
        if self.further_tilt_deg is not None:
            return (
                f"tilt the coverslip a further {self.further_tilt_deg:+.1f}° against the "
                "platform, as the remedy says"
            )
        return (
            f"a cover's reflection blanks the sample: tilt the {what} by "
            f"{self.tilt_deg - 0.5:.0f}-{self.tilt_deg + 0.5:.0f}°, as the remedy says"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "cover": self.cover,
            "tilt_deg": round(self.tilt_deg, 2),
            "seen_tilt_deg": round(self.seen_tilt_deg, 2),
            "depth_mm": round(self.depth_mm, 4),
            "saturated": round(self.saturated, 3),
            "blanked": round(self.blanked, 3),
            "further_tilt_deg": None
            if self.further_tilt_deg is None
            else round(self.further_tilt_deg, 2),
            "reference_beam_deg": None
            if self.reference_beam_deg is None
            else round(self.reference_beam_deg, 2),
            "why": self.why,
            "words": self.words(),
        }


def cover_tilt(estimate: PoseEstimate) -> CoverTilt | None:
    """The tilt a person should give the cover that blanks this scan's sample (None: no
    cover over it blanks it; a dish's floor lies beneath the sample, a sample blank for
    another reason, out of view, gets no tilt)."""
    report = estimate.artefacts
    found = () if report is None else report.interfaces
    over = [i for i in found if i.blanks and i.kind in ("coverslip", "liquid")]
    if not over:
        return None
    return _tilt_for(max(over, key=lambda i: i.blanked))


def clipping_cover_tilt(estimate: PoseEstimate) -> CoverTilt | None:
    """The tilt for a cover whose face clips the camera in most of its A-scans, where scans
    under it were not used (matched nothing, say) though it blanks too few to end the job by
    itself (``cover_tilt``): its streak corrupts the surface found beneath it (the fly under a
    coverslip 0.9° off the beam: every A-scan beneath clipped, 26 % blank, three scans
    matching nothing). None: no such cover."""
    report = estimate.artefacts
    found = () if report is None else report.interfaces
    over = [i for i in found if i.kind in ("coverslip", "liquid") and i.saturated >= 0.5]
    if not over:
        return None
    return _tilt_for(max(over, key=lambda i: i.saturated))


def _tilt_for(i: Interface) -> CoverTilt:
    """The tilt off the beam for the cover ``i`` (a coverslip's or a liquid's face)."""
    kind: CoverKind = "coverslip" if i.kind == "coverslip" else "liquid"
    return CoverTilt(
        cover=kind,
        tilt_deg=UNBLANK_TILT_DEG,
        seen_tilt_deg=float(i.tilt_deg) if math.isfinite(i.tilt_deg) else 0.0,
        depth_mm=float(i.depth_mm),
        saturated=float(i.saturated),
        blanked=float(i.blanked),
    )


def buried_words(estimate: PoseEstimate) -> str | None:
    """Why a scan kept too few points where a cover over the sample leaves nothing found
    beneath most of its A-scans without clipping the camera (so no ``cover_tilt``): what the
    cover does and what to do, or None where no cover does that. A coverslip resting on a
    sample near the top of the range (its face within ``NEAR_TOP_MM``): its faces merge with
    the sample's surface beneath (the ant under glass at 0.26 mm: nothing found beneath it in
    all of its A-scans, none clipped). The sample is in view: not the out-of-view words."""
    report = estimate.artefacts
    found = () if report is None else report.interfaces
    over = [
        i for i in found if i.kind in ("coverslip", "liquid") and i.blanked >= 0.5 and not i.blanks
    ]
    if not over:
        return None
    i = max(over, key=lambda i: i.blanked)
    kind: CoverKind = "coverslip" if i.kind == "coverslip" else "liquid"
    what = "a coverslip or glass lid" if kind == "coverslip" else "a liquid's surface"
    lift = "lift the coverslip off the sample" if kind == "coverslip" else "lower the liquid"
    blank = (
        f"leaves nothing found beneath it in {100 * i.blanked:.0f} % of its A-scans and clips "
        f"the camera in only {100 * i.saturated:.0f} %"
    )
    if i.depth_mm < NEAR_TOP_MM:
        return (
            f"{what} over the sample, its face at {i.depth_mm:.2f} mm depth (within "
            f"{NEAR_TOP_MM:.2f} mm of the top of the depth range), {blank}: there a cover's "
            "faces merge with the surface of a sample just beneath it. Remedy: lower the "
            f"sample (or move the reference arm) so that the cover lies at least {NEAR_TOP_MM:.2f}"
            f" mm within the range, or {lift} (clear of it, on spacers), then start again"
        )
    return (
        f"{what} over the sample, its face at {i.depth_mm:.2f} mm depth, {blank}: it buries the "
        f"sample's surface. Remedy: {lift} (clear of it, on spacers), or "
        f"{unblank_words(kind, tilt_deg=UNBLANK_TILT_DEG)}, then start again"
    )


def tilt_for_reference(
    cover: Interface,
    *,
    R_seen: FloatArray,
    T_oct_platform: FloatArray,
    T_oct_sample: FloatArray,
    T_reference: FloatArray,
) -> CoverTilt | None:
    """The remedy for a coverslip lost as the robot turned the sample (``judge.cover_problem``):
    the further tilt against the platform, about its y axis, that leaves it
    ``UNBLANK_TILT_DEG`` off the beam (or as near as a tilt about that axis comes) at the
    reference pose. The coverslip rides on the platform with the sample: its normal as seen
    (``cover.normal``, the sample's rotation then ``R_seen``) is carried to the current pose
    (``T_oct_sample``), turned about the platform's y (``T_oct_platform``, the hand-eye
    estimate: its error turns the axis only) and carried on by what is still to go, to
    ``T_reference``. None: not a coverslip (a liquid stays level), its normal not known, or
    set for the reference already (under ``MIN_FURTHER_TILT_DEG`` to go)."""
    if cover.kind != "coverslip" or cover.normal is None:
        return None
    R_now = np.asarray(T_oct_sample, dtype=np.float64)[:3, :3]
    n_now = R_now @ np.asarray(R_seen, dtype=np.float64).T @ np.asarray(cover.normal)
    R_go = np.asarray(T_reference, dtype=np.float64)[:3, :3] @ R_now.T
    axis = np.asarray(T_oct_platform, dtype=np.float64)[:3, 1]
    if not (np.all(np.isfinite(n_now)) and np.all(np.isfinite(R_go)) and np.all(np.isfinite(axis))):
        return None
    axis = axis / np.linalg.norm(axis)
    t = np.radians(np.arange(-MAX_FURTHER_TILT_DEG, MAX_FURTHER_TILT_DEG + 1e-9, 0.05))
    # Rodrigues: n_now turned by each t about the axis, then carried to the reference.
    turned = (
        np.outer(n_now, np.cos(t))
        + np.outer(np.cross(axis, n_now), np.sin(t))
        + np.outer(axis * float(axis @ n_now), 1.0 - np.cos(t))
    )
    beam_deg = np.degrees(np.arccos(np.clip(np.abs((R_go @ turned)[2]), 0.0, 1.0)))
    best = int(np.argmin(np.abs(beam_deg - UNBLANK_TILT_DEG) + 1e-6 * np.abs(t)))
    if abs(math.degrees(float(t[best]))) < MIN_FURTHER_TILT_DEG:
        return None
    return CoverTilt(
        cover="coverslip",
        tilt_deg=UNBLANK_TILT_DEG,
        seen_tilt_deg=float(cover.tilt_deg) if math.isfinite(cover.tilt_deg) else 0.0,
        depth_mm=float(cover.depth_mm),
        saturated=float(cover.saturated),
        blanked=float(cover.blanked),
        further_tilt_deg=round(float(np.degrees(t[best])), 2),
        reference_beam_deg=round(float(beam_deg[best]), 2),
    )


def lost_cover_tilt(
    cover: Interface | None,
    *,
    R_seen: FloatArray | None,
    estimate: PoseEstimate,
    T_oct_platform: FloatArray | None,
    T_reference: FloatArray,
) -> CoverTilt | None:
    """``tilt_for_reference`` for a scan refused because the coverslip seen earlier (``cover``,
    the sample's rotation then ``R_seen``) is not seen now: None where the scan did not match,
    where its cover was corrected after all, or where the run never knew where the cover was."""
    found = () if estimate.artefacts is None else estimate.artefacts.interfaces
    if cover is None or R_seen is None or T_oct_platform is None or not estimate.quality.matched:
        return None
    if any(i.corrected for i in found):
        return None
    return tilt_for_reference(
        cover,
        R_seen=R_seen,
        T_oct_platform=T_oct_platform,
        T_oct_sample=estimate.T_oct_sample,
        T_reference=T_reference,
    )


#: A lost coverslip's delay as its seen thickness and its angle now predict it, against the
#: platform's shift taken off (``unseen_layer``), agree within this (µm: the shift's few µm
#: far from the reference, the thickness's from a 3.5 µm depth grid).
GLASS_AGREES_UM = 10.0


def lost_glass_disagrees(
    cover: Interface, layer_um: float, *, estimate: PoseEstimate, R_seen: FloatArray | None
) -> str | None:
    """Why a scan whose unseen glass's delay ``layer_um`` was taken off (the platform's shift)
    cannot be used where the run saw ``cover`` earlier (the sample's rotation then ``R_seen``):
    None where that cover is a coverslip whose delay, (n - 1)·t / cos θ from its seen
    thickness t and its angle θ to the beam now, agrees with ``layer_um`` (or is not known),
    else the two figures in words."""
    if cover.kind != "coverslip":
        return (
            f"a {cover.kind} over the sample, seen earlier in this run at {cover.depth_mm:.2f} mm "
            f"depth, is not seen in this scan, and the platform lies {layer_um:.0f} µm deeper "
            "than at the reference: only a glass's delay is taken off the estimate (a liquid "
            "delays the sample less than the platform beneath it). Remedy: keep the liquid's "
            "surface within ~3° of level, so that it shows in every scan"
        )
    if cover.thickness_mm is None or cover.normal is None or R_seen is None:
        return None
    R_now = np.asarray(estimate.T_oct_sample, dtype=np.float64)[:3, :3]
    n_now = R_now @ np.asarray(R_seen, dtype=np.float64).T @ np.asarray(cover.normal)
    cos_beam = abs(float(n_now[2])) / float(np.linalg.norm(n_now))
    if not math.isfinite(cos_beam) or cos_beam <= 0.0:
        return None
    index = cover.refractive_index or 1.52
    expected_um = (index - 1.0) * cover.thickness_mm * 1000.0 / cos_beam
    if abs(expected_um - layer_um) <= GLASS_AGREES_UM:
        return None
    off_deg = math.degrees(math.acos(min(1.0, cos_beam)))
    return (
        f"the coverslip seen earlier in this run at {cover.depth_mm:.2f} mm depth is not seen "
        f"in this scan, and the platform lies {layer_um:.0f} µm deeper than at the reference "
        f"where that glass ({1000 * cover.thickness_mm:.0f} µm, {off_deg:.1f}° off the beam "
        f"now) delays it by {expected_um:.0f} µm: the delay cannot be taken off "
        "(another layer, or the platform read wrong). Remedy: tilt the coverslip so that its "
        "faces show in every scan (2-3° off the beam at the reference pose), or take it away"
    )
