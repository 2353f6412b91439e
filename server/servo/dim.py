"""A dim session's scans (an outside tester's case: the fly put back in a session 18 dB
dimmer, its noise floor 6 dB up): each scan segments only the brighter part of the surface,
and sparsely, the same way every scan, so the estimates agree with each other while they
share a bias no scatter shows. At the half preset such a job ended ``settled`` "back within
±0.20° and ±5 µm" truly 0.40° off, and said the sample changed (31 % of its reference's
surface not found again) where only the session had.

The data tells it: a dim scan keeps fewer points per area of the surface it finds again
than its reference did (``density``: its kept points over the reference's, per share of
the reference found again). A cut or eroded sample loses points with the surface it lost
(its density stays ~1); between sessions of the simulator at ``rig`` realism (±6 dB) it
stays above 0.9 (``DIM_DENSITY``). Such scans earn no bound (``dim_end``: no ``settled``
verdict on them, and none reported), a converged verdict resting on them says so, a dim
follow-up scan is named (``scan_dimness``, as ``reference_check`` names a dim reference),
and the surface they do not find again is not called a change of the sample where nothing
else reads changed (``unmatched_only``).
"""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Sequence

from server.estimation.estimator import PoseEstimate
from server.estimation.quality import (
    CHANGED_MAX_SCALE_PCT,
    CHANGED_MIN_MATCHED,
    DEFORMED_MIN_UM,
    PoseQuality,
    offset_changed,
)
from server.servo.params import JobState
from server.servo.records import IterationRecord

__all__ = [
    "DIM_DENSITY",
    "DIM_SCANS",
    "VERDICT_SCANS",
    "Dimness",
    "dim_end",
    "dimness",
    "scan_dimness",
    "unmatched_only",
]

#: A scan whose density (its kept points per share of the reference found again, over the
#: reference's points) is below this is far dimmer than its reference. Measured on the
#: tester's fly (half preset, fast, pca+icp, the session's noise floor +6 dB), the fast
#: plan's windows: 0.92-0.94 at -6 dB (the simulator's widest session draw), 0.79-0.80 at
#: -12 dB (converged, truly 0.006° off), 0.68-0.71 at -15 dB, 0.59 at -18 dB (settled
#: "±0.20°" truly 0.40° off); its full scans 1.07-1.09 at all of these. A cut sample's
#: stays ~1 (its points lost with its surface); no trial of the domain (half), paper (full)
#: or changed (half) sets came under it. At the full preset the -18 dB session's windows
#: read 0.75, its full scan 1.04 (converged, truly 0.02° off): ``VERDICT_SCANS``.
DIM_DENSITY = 0.75
#: The last used scans on the reference's grid weighed for a bound (``trace_bound.MAX_SCANS``).
DIM_SCANS = 10
#: For a converged verdict, the scans it rests on (2 in a row; its bound's others before):
#: at -15 dB the fast plan's windows keep 0.6x the points (density 0.7) where its last, full
#: scan keeps 1.09x with all of the surface found (truly 0.015° off): that one is not dim.
VERDICT_SCANS = 2


@dataclasses.dataclass(frozen=True)
class Dimness:
    """How the last scans' clouds compare with the reference's (their medians)."""

    points_ratio: float
    """Their kept points over the reference's."""
    matched: float
    """The share of the reference's surface they find again."""
    what: str
    """Which scans, in words (``the last 8 scans``)."""
    cover: str | None = None
    """The cover they saw over the sample, in words (``the coverslip``; ``covered``): what
    dims them then is the cover, not the scanner (None: none seen)."""

    @property
    def density(self) -> float:
        return self.points_ratio / max(self.matched, 1e-6)

    @property
    def dim(self) -> bool:
        return self.density < DIM_DENSITY

    def words(self) -> str:
        """What the scans show, in words."""
        if self.cover is not None:
            return (
                f"{self.what} far dimmer than the reference's beneath {self.cover} over the "
                f"sample (keeping {100 * self.points_ratio:.0f} % of its points where "
                f"{100 * self.matched:.0f} % of its surface is found again: what the cover dims "
                "and hides, no sign that the sample changed nor of the scanner's focus)"
            )
        return (
            f"{self.what} far dimmer than the reference's (keeping {100 * self.points_ratio:.0f} "
            f"% of its points where {100 * self.matched:.0f} % of its surface is found again: a "
            "dim session's sparse cloud, whose unmatched share is no sign that the sample changed)"
        )

    def remedy(self) -> str:
        if self.cover is not None:
            lift = "lower the liquid" if "liquid" in self.cover else "lift it off the sample"
            return (
                f"{lift} and take the scans again, or take a new reference with the same "
                "cover over the sample, tilted 2-3° off the beam so that its faces show"
            )
        return (
            "check the scanner's focus and light source (and that the sample is not drying) "
            "and take the scans again, or take a new reference in this session"
        )


def dimness(
    records: Sequence[IterationRecord],
    *,
    reference_points: int | None,
    own_pattern: str,
    last: int = DIM_SCANS,
) -> Dimness | None:
    """The last used scans on the reference's grid (full or a window of it: both the
    reference's pitch) against the reference's kept cloud; None: no reference count, or no
    such scan with a match to weigh (``pca``). ``last``: how many (the latest)."""
    if reference_points is None or reference_points <= 0:
        return None
    ratios: list[float] = []
    matched: list[float] = []
    for r in reversed(records):
        if r.rejected or r.failed_scan or r.bringing_in:
            continue
        if r.pattern is not None and r.pattern.split("@")[0] != own_pattern:
            continue
        if r.matched_reference_fraction is None:
            continue
        ratios.append(r.n_points / reference_points)
        matched.append(r.matched_reference_fraction)
        if len(ratios) >= last:
            break
    if not ratios:
        return None
    return Dimness(
        points_ratio=statistics.median(ratios),
        matched=statistics.median(matched),
        what=f"the last {len(ratios)} scans are" if len(ratios) > 1 else "the last scan is",
    )


def scan_dimness(estimate: PoseEstimate, *, reference_points: int | None) -> Dimness | None:
    """One scan's (the follow-up's) cloud against the reference's, as ``dimness``."""
    m = estimate.quality.matched_reference_fraction
    if reference_points is None or reference_points <= 0 or m is None:
        return None
    ratio = len(estimate.points_mm) / reference_points
    return Dimness(points_ratio=ratio, matched=m, what="the follow-up scan is")


def unmatched_only(quality: PoseQuality) -> bool:
    """Whether ``quality`` reads changed by its unmatched share alone (its size, surface
    and shape as the reference's): what a dim session explains."""
    m = quality.matched_reference_fraction
    if not quality.changed or m is None or m >= CHANGED_MIN_MATCHED:
        return False
    scale, axes = quality.scale_change_pct, quality.scale_change_axes_pct
    d = quality.deformation_um
    return not (
        (scale is not None and abs(scale) > CHANGED_MAX_SCALE_PCT)
        or (axes is not None and max(abs(a) for a in axes) > CHANGED_MAX_SCALE_PCT)
        or (d is not None and d > DEFORMED_MIN_UM)
        or offset_changed(quality.surface_offset_um, quality.surface_offset_std_um)
    )  # (``scale_held``: what the view cannot tell of a change, no reading of one)


def dim_end(dim: Dimness | None, state: JobState, why: str, *, series: str) -> tuple[JobState, str]:
    """A job's end (``state``, ``why``) on scans ``dim`` says are far dimmer than the
    reference's: a ``settled`` one's bound is no bound (its scans share a bias no scatter
    shows), so the job fails with the series' own words ``series`` and what to do; a
    converged one keeps its verdict (its scans met the tolerance) with the words; a failure
    gets them as its remedy. Unchanged where ``dim`` is None or not dim."""
    if dim is None or not dim.dim:
        return state, why
    if state == JobState.SETTLED:
        return JobState.FAILED, (
            f"{series}; {dim.words()}: their estimates share the bias of a sparse, dim cloud "
            "that no scan-to-scan scatter shows, so no bound on how close the sample is can be "
            f"quoted; {dim.remedy()}"
        )
    if state == JobState.CONVERGED:
        return state, f"{why}; but {dim.words()}: compare the volumes with that in mind"
    return state, f"{why}; {dim.words()}: {dim.remedy()}"
