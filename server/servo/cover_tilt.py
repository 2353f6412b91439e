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

from server.estimation.artefacts import UNBLANK_TILT_DEG, Interface, unblank_words
from server.estimation.estimator import PoseEstimate

__all__ = ["CoverKind", "CoverTilt", "cover_tilt"]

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

    @property
    def why(self) -> str:
        """What the cover does, in words."""
        what = "a coverslip or glass lid" if self.cover == "coverslip" else "a liquid's surface"
        return (
            f"{what} over the sample, {self.depth_mm:.2f} mm deep and within "
            f"{max(self.seen_tilt_deg, 0.1):.1f}° of facing the beam, clips the camera in "
            f"{100 * self.saturated:.0f} % of its A-scans and blanks what lies beneath it (nothing "
            f"found beneath in {100 * self.blanked:.0f} %)"
        )

    def words(self) -> str:
        """The person's instruction, one sentence."""
        return f"{unblank_words(self.cover, tilt_deg=self.tilt_deg)}, then start again"

    def reason(self) -> str:
        """Why the job ends, short: the words the ``too few points`` end gives in brackets
        (what the scan showed follows, with the instruction: ``with_artefacts``)."""
        what = "coverslip" if self.cover == "coverslip" else "liquid's surface"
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
    i: Interface = max(over, key=lambda i: i.blanked)
    kind: CoverKind = "coverslip" if i.kind == "coverslip" else "liquid"
    return CoverTilt(
        cover=kind,
        tilt_deg=UNBLANK_TILT_DEG,
        seen_tilt_deg=float(i.tilt_deg) if math.isfinite(i.tilt_deg) else 0.0,
        depth_mm=float(i.depth_mm),
        saturated=float(i.saturated),
        blanked=float(i.blanked),
    )
