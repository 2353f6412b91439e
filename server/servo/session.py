"""Taking a reference and preparing a repositioning: the steps `octservo demo` and the
server share, so both run the very same pipeline.

A reference C-scan is estimated with the paper's PCA (there is no reference yet to refine
against); the stored reference then gives the loop its target ``s*`` (its ``T_oct_sample``)
and, for ``method="pca+icp"``, the cloud that ICP registers onto.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Unpack

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import Hexapod, OctScanner, Volume
from server.estimation.artefacts import unblank_words
from server.estimation.estimator import (
    EstimatorOptions,
    PlaneHint,
    PoseEstimate,
    PoseEstimator,
    make_reference,
)
from server.estimation.segmentation import SegmentationParams
from server.estimation.site import SiteRegion
from server.geometry.transforms import FloatArray
from server.servo.cover_tilt import cover_tilt
from server.servo.observe import observe
from server.servo.params import Method, ServoParams
from server.servo.records import Reference


@dataclasses.dataclass(frozen=True)
class ReferenceAcquisition:
    """One reference C-scan and what the pipeline saw in it."""

    volume: Volume
    estimate: PoseEstimate
    """The PCA estimate of the volume (``estimate.points_mm`` is the segmented cloud)."""
    robot_q: FloatArray
    """Hexapod axes at acquisition (X, Y, Z mm, U, V, W deg)."""


def acquire_reference(
    *,
    scanner: OctScanner,
    hexapod: Hexapod,
    T_oct_base_estimate: npt.ArrayLike,
    params: SegmentationParams,
) -> ReferenceAcquisition:
    """Acquire a C-scan now and estimate the sample's pose in it (PCA, eqs. 1-8). The platform
    plane hint comes from the controller's hand-eye estimate, never the simulator's truth."""
    q = np.asarray(hexapod.q(), dtype=np.float64)
    seen = observe(
        scanner=scanner,
        hexapod=hexapod,
        T_oct_base_estimate=T_oct_base_estimate,
        estimator=PoseEstimator(method="pca", params=params),
    )
    return ReferenceAcquisition(volume=seen.volume, estimate=seen.estimate, robot_q=q)


#: The fewest surface points a reference may have: four times what a servoed scan needs, so
#: that a put-back seeing a quarter of it still has enough.
MIN_REFERENCE_POINTS = 4 * ServoParams().min_points


class ReferenceUnusable(ValueError):
    """A C-scan that cannot serve as the loop's reference; the message says why and what to do."""


def too_few_points(n_points: int, *, min_points: int = MIN_REFERENCE_POINTS) -> str | None:
    """Why a reference of ``n_points`` surface points cannot serve (a sentence), or None."""
    if n_points >= min_points:
        return None
    return (
        f"only {n_points} surface points were segmented (at least {min_points} are "
        "needed): check that the sample is in the field of view and the segmentation "
        "threshold suits it, or take the reference on a finer grid (a coarse one sees few "
        "points of a small, flat or steep sample)"
    )


def reference_problem(
    estimate: PoseEstimate, *, min_points: int = MIN_REFERENCE_POINTS
) -> str | None:
    """Why a C-scan cannot serve as a reference (a sentence for the operator), or None."""
    q = estimate.quality
    if (tilt := cover_tilt(estimate)) is not None:
        # Its reflection blanks the sample: the reference would hold only the part of it
        # left to see (or too little, for reasons that are not the segmentation's), and
        # every follow-up would servo to that part (a fly put back 7° off read as 65°).
        return (
            f"{tilt.why}, so this scan holds only part of the sample's surface ({q.n_points} "
            f"points): {unblank_words(tilt.cover, tilt_deg=tilt.tilt_deg)}, keep it so for "
            "every follow-up, and take the reference again"
        )
    if (why := too_few_points(q.n_points, min_points=min_points)) is not None:
        return why
    if q.touches_fov_border:
        return "the sample touches the field of view's border: move it into the middle first"
    return None


class ObservedEstimator(PoseEstimator):
    """A ``PoseEstimator`` that hands each estimate to a callback, so that a viewer can show
    the cloud of the iteration the loop reports (its records carry no points)."""

    def __init__(
        self,
        *,
        on_estimate: Callable[[PoseEstimate], None] | None = None,
        **kwargs: Unpack[EstimatorOptions],
    ) -> None:
        super().__init__(**kwargs)
        self.on_estimate = on_estimate
        self.last: PoseEstimate | None = None

    def estimate(
        self,
        volume: Volume,
        *,
        platform_plane_hint: PlaneHint | None = None,
        previous_T_oct_sample: npt.ArrayLike | None = None,
        predicted_T_oct_sample: npt.ArrayLike | None = None,
    ) -> PoseEstimate:
        out = super().estimate(
            volume,
            platform_plane_hint=platform_plane_hint,
            previous_T_oct_sample=previous_T_oct_sample,
            predicted_T_oct_sample=predicted_T_oct_sample,
        )
        self.last = out
        if self.on_estimate is not None:
            self.on_estimate(out)
        return out


def build_reference(
    reference: Volume | npt.ArrayLike,
    *,
    method: Method,
    params: SegmentationParams,
    platform_plane_hint: PlaneHint | None = None,
    T_oct_sample: npt.ArrayLike | None = None,
    on_estimate: Callable[[PoseEstimate], None] | None = None,
    site: SiteRegion | None = None,
    platform_offset_um: float | None = None,
) -> Reference:
    """The loop's target from a reference: its volume (segmented with ``params``) or its stored
    (n, 3) cloud, and its stored pose (default: the cloud's PCA frame). ``ReferenceUnusable``
    for a volume that segments too few points to servo to (a stored cloud was checked when it
    was acquired, ``reference_problem``). ``site``: a marked site of the reference (its oct
    frame), to which the estimator's registration is weighted (``estimation.site``).
    ``platform_offset_um``: a stored cloud's platform against the robot's prediction, stored
    with it (``PoseQuality.platform_offset_um``; a volume's is measured)."""
    is_volume = isinstance(reference, Volume)
    try:
        model = make_reference(
            reference,
            params=params,
            platform_plane_hint=platform_plane_hint,
            T_oct_sample=T_oct_sample,
            platform_offset_um=platform_offset_um,
        )
    except ValueError as exc:  # under 4 points: no cloud at all
        if not is_volume:
            raise
        raise ReferenceUnusable(f"the reference cannot be used: {too_few_points(0)}") from exc
    if is_volume and (why := too_few_points(len(model.points_mm))) is not None:
        raise ReferenceUnusable(f"the reference cannot be used: {why}")
    estimator = ObservedEstimator(
        method=method, params=params, reference=model, on_estimate=on_estimate, site=site
    )
    return Reference(
        T_oct_sample=model.T_oct_sample, estimator=estimator, n_points=len(model.points_mm)
    )
