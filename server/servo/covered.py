"""What a cover seen over the sample explains in a verdict's words: the share of the reference's
surface not found again beneath it, and a cloud dimmer than the reference's, are the cover's,
not a change of the sample nor a fault of the scanner's focus or light source.

The artefacts set's test 7 (the fly under 2 mm of liquid tilted 0.5°, none at its reference;
full preset, fast, pca+icp) ended ``settled`` "… but its change leaves the rotation defined only
to ±0.20° …; the sample changed since its reference (… 16 % of the reference's surface is not
found again)", truly 1.4 µm and 0.006° from it with nothing of the fly changed: the liquid hid
that surface (its size, surface offset and shape read as the reference's). Its test 5 (the
ant under a coverslip resting on it, none at its reference; tilted 2° as its remedy asked)
failed "the last 8 scans are far dimmer than the reference's …; check the scanner's focus and
light source (and that the sample is not drying)", truly 0.016° from it: the glass over the
ant dims it (its faces' streak, a face near facing the beam), not the scanner.
"""

from __future__ import annotations

from typing import Literal

from server.estimation.estimator import PoseEstimate
from server.servo.dim import unmatched_only

__all__ = ["CoverOver", "cover_name", "cover_over", "hidden_words"]

CoverOver = Literal["coverslip", "liquid"]


def cover_over(estimate: PoseEstimate | None) -> CoverOver | None:
    """The cover the scan saw over the sample: a coverslip or glass lid, or a liquid's
    surface (the first found where both show), or a coverslip tilted out of view whose delay
    was taken off (``PoseQuality.unseen_layer_um``: seen earlier, its faces now reflect past
    the scanner; test 5's after its tilt, 38 % of the ant then not found again); None: none."""
    if estimate is None:
        return None
    report = estimate.artefacts
    for i in () if report is None else report.interfaces:
        if i.kind == "coverslip" or i.kind == "liquid":
            return i.kind
    return "coverslip" if estimate.quality.unseen_layer_um is not None else None


def cover_name(cover: CoverOver) -> str:
    """The cover in words."""
    return "the coverslip" if cover == "coverslip" else "the liquid's surface"


def hidden_words(estimate: PoseEstimate) -> str | None:
    """A verdict's words where the scan reads changed by its unmatched share alone
    (``dim.unmatched_only``) beneath a cover it saw: that share is what the cover hides, no
    sign that the sample changed (the rotation it leaves undefined, ``ending.
    HIDDEN_UNDEFINED_DEG``, is said with the verdict). None: no cover seen, or something else
    reads changed (then ``change_words`` says it)."""
    cover = cover_over(estimate)
    m = estimate.quality.matched_reference_fraction
    if cover is None or m is None or not unmatched_only(estimate.quality):
        return None
    return (
        f"{100.0 * (1.0 - m):.0f} % of the reference's surface is not found again beneath "
        f"{cover_name(cover)} over the sample, which hides it (its size, surface and shape read "
        "as the reference's: no sign that the sample changed); for a closer return, take the "
        "scans with the same cover over the sample as at its reference, or with none at both"
    )
