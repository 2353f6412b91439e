"""A run's result (``ServoLoop``'s end): the follow-up scan of a run that reached the
reference (``acquire_followup``: a C-scan on the configured grid, estimated, its pose the one
a biopsy stores; a scan that matched nothing fails the job unconfirmed) and the
``ServoResult`` from the run's state, with its final error bound (``ending.run_bound``; none
where its last scans are far dimmer than the reference's: ``dim``)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from server.devices.interfaces import DeviceError, Hexapod, OctScanner, RigClock, Volume
from server.estimation.estimator import PoseEstimate
from server.estimation.verify import scan_problem
from server.servo.cover_tilt import CoverTilt
from server.servo.dim import DIM_SCANS, scan_dimness
from server.servo.ending import (
    defined_rotation_deg,
    defined_translation_mm,
    dim_scans,
    run_bound,
)
from server.servo.observe import observe
from server.servo.params import JobState, Method
from server.servo.reach import Replacement
from server.servo.records import Reference, ServoResult
from server.servo.steps import RunState

__all__ = ["Followup", "run_result", "take_followup"]


@dataclasses.dataclass(frozen=True)
class Followup:
    """The run's end after its follow-up scan: the state and reason (failed where the scan
    was not taken or matched nothing), and the scan and its estimate (None: none taken)."""

    state: JobState
    reason: str
    volume: Volume | None = None
    estimate: PoseEstimate | None = None


def take_followup(
    run: RunState,
    state: JobState,
    reason: str,
    *,
    scanner: OctScanner,
    hexapod: Hexapod,
    T_oct_base: np.ndarray,
    reference: Reference,
) -> Followup:
    """The follow-up C-scan on the configured grid, estimated from the run's last accepted
    pose, for a run that ended ``state`` with ``reason`` (the loop books its compute)."""
    try:
        obs = observe(
            scanner=scanner,
            hexapod=hexapod,
            T_oct_base_estimate=T_oct_base,
            estimator=reference.estimator,
            previous=run.previous,
        )
    except DeviceError as exc:
        return Followup(JobState.FAILED, f"follow-up acquisition failed: {exc}")
    estimate = obs.estimate
    words = scan_problem(estimate.quality, estimate.points_mm, grid=run.own_pattern)
    if words is not None:  # matched nothing: no pose to store, unconfirmed
        return Followup(JobState.FAILED, f"the follow-up scan: {words}", obs.volume, estimate)
    # As a reference is checked at acquisition (``reference_check``): words, not a refusal
    # (its pose is the servoed one's; what it shows is for the person to weigh).
    dim = scan_dimness(estimate, reference_points=reference.n_points)
    if dim is not None and dim.dim and "far dimmer than the reference" not in reason:
        reason = (
            f"{reason}; {dim.words()}: compare the volumes with that in mind, or {dim.remedy()}"
        )
    return Followup(state, reason, obs.volume, estimate)


def run_result(
    run: RunState,
    end: Followup,
    *,
    clock: RigClock,
    method: Method,
    replacement: Replacement | None = None,
    cover_tilt: CoverTilt | None = None,
    unbounded: bool = False,
) -> ServoResult:
    """The run's ``ServoResult`` as it ended (``end``): a failed run's remedy kept, its
    bound made from its last scans (the verdict's, where the verdict made it); none where
    the verdict found them too few to say how close (``unbounded``, ``settle.Ended``)."""
    failed = end.state == JobState.FAILED
    estimate = run.estimate
    # A bound of scans far dimmer than the reference's is none (``dim``): a job whose verdict
    # it refused for that reports none either (a converged one keeps its: its scans met the
    # tolerance, and its words say where they were far dimmer).
    dim = end.state != JobState.CONVERGED and dim_scans(run, last=DIM_SCANS) is not None
    # Nor one whose verdict found its scans too few to say how close, and said so (an outside
    # tester's branch under a nearly level coverslip: failed "too few", truly 77 µm off, its
    # bound95 reported ±9.8 µm).
    disowned = failed and unbounded
    bound = (
        None
        if dim or disowned
        else run_bound(
            run,
            method=method,
            defined_deg=0.0 if estimate is None else defined_rotation_deg(estimate),
            defined_mm=0.0 if estimate is None else defined_translation_mm(estimate),
        )
    )
    return ServoResult(
        state=end.state,
        reason=end.reason,
        iterations=len(run.records),
        final_error=run.last_error,
        final_estimate=estimate,
        followup_volume=end.volume,
        followup_estimate=end.estimate,
        records=run.records,
        wall_s=time.perf_counter() - run.t0_s,
        rig_time_s=clock.now_s() - run.rig_t0_s,
        replacement=replacement if failed else None,
        cover_tilt=cover_tilt if failed else None,
        bound=bound,
    )
