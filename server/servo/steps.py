"""What the servo loop's steps (``ServoLoop``: observe → judge → command → move → record)
carry: the run's state, what each step hands the next, how a run starts, the command's law
and convergence, and the conversions the records need."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from server.devices.interfaces import (
    DeviceError,
    HexapodFaultError,
    HexapodLimitError,
    OctScanner,
    scan_patterns,
    takes_regions,
)
from server.devices.presets import ScanPreset
from server.estimation.artefacts import Interface
from server.estimation.estimator import PoseEstimate, change_words
from server.estimation.quality import rotation_defined_deg, translation_defined_mm
from server.geometry.transforms import FloatArray, pose_error
from server.servo.convergence import ConvergenceTracker, ServoStatus
from server.servo.law import Gain, camera_twist_from_sample_twist, feature_error, sample_twist
from server.servo.moves import Move, MoveLimiter
from server.servo.params import JobState, Method, ServoParams
from server.servo.reach import RemedyKind, Replacement
from server.servo.records import IterationRecord
from server.servo.safety import EstimateGate, GateVerdict, SafetyEnvelope
from server.servo.settle import EXTRA_SCANS, EndBound, end_state, records_bound, vouches
from server.servo.strategy import FastPlan


class JobEnds(Exception):
    """A step ends the job: how, and why in words (``ServoLoop`` ends it so); with what a
    person should do to the sample where the robot cannot correct it."""

    def __init__(
        self, state: JobState, reason: str, *, replacement: Replacement | None = None
    ) -> None:
        super().__init__(reason)
        self.state: JobState = state
        self.reason = reason
        self.replacement = replacement


@dataclasses.dataclass
class RunState:
    """One run's state, carried from step to step: what it began with, and what each
    iteration leaves for the next."""

    t0_s: float
    """The compute wall clock (``perf_counter``) when the run began."""
    rig_t0_s: float
    """The rig clock when it began."""
    own_pattern: ScanPreset
    """The scanner's configured grid (the reference's, which the verdicts need)."""
    min_points: int
    """Fewest points a scan on that grid must keep (the sample not lost)."""
    tracker: ConvergenceTracker
    """The paper strategy's convergence verdict."""
    gate: EstimateGate
    """Judges each estimate against the prediction of the last step."""
    plan: FastPlan | None
    """The fast strategy's patterns, holds and verdict (None: the paper strategy)."""
    limiter: MoveLimiter
    """The robot's step within the workspace and the safety envelope."""
    records: list[IterationRecord] = dataclasses.field(default_factory=list)
    failed_scans: int = 0
    """Scans not used in a row: matched nothing, or too little near the goal."""
    previous: FloatArray | None = None
    """The last accepted estimate (the next estimate's warm start, the follow-up's)."""
    estimate: PoseEstimate | None = None
    """The last estimate, accepted or not (the result's ``final_estimate``)."""
    last_error: FloatArray | None = None
    """The last accepted estimate's pose error (the result's ``final_error``)."""
    last_scale: float = 1.0
    """The factor of the last accepted estimate's step (its convergence counts it)."""
    cover: Interface | None = None
    """A cover over the sample (a coverslip, a liquid) this run has seen and looked beneath:
    a later scan near the goal that does not see it is not used (``judge.cover_problem``)."""
    floor: Interface | None = None
    """A glass floor under the sample (a dish's bottom) this run has seen: the platform
    beneath it reads deeper through its glass, which says nothing of a cover over the sample
    (``judge.unseen_layer``)."""
    reach_checked: bool = False
    """Whether the whole correction was checked against the robot's limits (once, at the
    first accepted estimate, before any motion)."""
    extra_scans: int = 0
    """Scans taken at rest after a ``converged`` verdict that its bound did not vouch for
    (``settle.EXTRA_SCANS`` at most: the bound narrows with the scans)."""


@dataclasses.dataclass(frozen=True)
class Seen:
    """observe: what this iteration's scan saw."""

    iteration: int
    pattern: ScanPreset | None
    """The plan's pattern (None: the scanner's configured grid, the paper strategy)."""
    q_before: FloatArray
    """Hexapod axes before the move (X Y Z mm, U V W deg)."""
    estimate: PoseEstimate
    timings_s: dict[str, float]
    """``acquire`` and ``estimate.<stage>``; command and move add theirs."""


@dataclasses.dataclass(frozen=True)
class Judged:
    """judge: whether the scan is used, and how."""

    verdict: GateVerdict
    failed: str | None
    """Why the scan cannot be used, in words (None: it can)."""
    bringing_in: bool
    """The sample touches the border far from the reference: translated in, not judged."""
    n_kept: int
    """Points kept from the scan (its cloud with the detail for ICP)."""
    control_t0_s: float
    """When the control's time (``timings_s["control"]``) began: at the verdict."""


@dataclasses.dataclass(frozen=True)
class Command:
    """command: the law's twist, the convergence verdict, and the robot's step."""

    T_seen: FloatArray
    """The pose the record shows (``seen_pose``)."""
    error: FloatArray
    """Pose error with the paper's sign, reference − current (mm x3, deg x3)."""
    v_o: FloatArray
    omega_o: FloatArray
    """The commanded sample twist (mm/s, rad/s, oct frame) before saturation."""
    status: ServoStatus
    hold: bool
    """The fast plan's verification: the platform stays still for a scan."""
    done: bool
    """No step: the verdict is in, a stop came, or the estimate was not accepted."""
    move: Move
    out_of_reach: Replacement | None = None
    """The whole correction is beyond the robot's limits: what a person should do (no step)."""
    settled: bool = True
    """The move waits for the platform to settle: False only before a look that steers and
    never judges (``FastPlan.steers_next``), on a hexapod that takes unsettled moves."""


# -- a run's start --------------------------------------------------------------------------
def judges(
    params: ServoParams, *, safety: SafetyEnvelope, dt_s: float
) -> tuple[ConvergenceTracker, EstimateGate]:
    """The paper strategy's convergence verdict, and the gate on each estimate."""
    tol_t_mm, tol_r_deg = params.tolerances()
    tracker = ConvergenceTracker(
        tol_t_mm=tol_t_mm,
        tol_r_deg=tol_r_deg,
        k=params.k_converged,
        k_grow=params.k_diverging,
        criterion=params.convergence,
        contraction=params.contraction(dt_s),
    )
    gate = EstimateGate(
        envelope=safety,
        hard_mm=params.max_jump_mm,
        hard_deg=params.max_jump_deg,
        max_rejections=params.max_rejections,
    )
    return tracker, gate


def min_points(params: ServoParams, reference_points: int | None) -> int:
    """Fewest points a scan on the reference's grid must keep (the sample not lost)."""
    if reference_points is None:
        return params.min_points
    return max(params.min_points, int(params.min_point_fraction * reference_points))


def scan_grids(scanner: OctScanner) -> tuple[tuple[ScanPreset, ...], ScanPreset]:
    """The scanner's patterns and its configured grid (the reference's, which the verdict
    needs), looked up once a run: they do not change while it runs."""
    patterns = scan_patterns(scanner)
    own = (
        patterns[0] if patterns else ScanPreset("configured", scanner.shape, scanner.voxel_size_um)
    )
    return patterns or (own,), own


def fast_plan(
    params: ServoParams,
    *,
    scanner: OctScanner,
    patterns: tuple[ScanPreset, ...],
    own_pattern: ScanPreset,
) -> FastPlan | None:
    """The fast strategy's plan (None: the paper strategy)."""
    if params.strategy != "fast":
        return None
    tol_t_mm, tol_r_deg = params.tolerances()
    return FastPlan(
        patterns=patterns,
        reference_pattern=own_pattern,
        tol_t_mm=tol_t_mm,
        tol_r_deg=tol_r_deg,
        params=params.fast,
        regions=takes_regions(scanner),
    )


# -- the command's law and convergence ----------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Law:
    """What the control law makes of an estimate."""

    T_seen: FloatArray
    """The pose the scan saw (``seen_pose``)."""
    e: FloatArray
    """The law's feature error (mm, rad; translation only while bringing the sample in)."""
    error: FloatArray
    """Pose error with the paper's sign, reference − current (mm x3, deg x3)."""
    lambda_t: Gain
    lambda_r: Gain
    """The gains (the fast plan's step fraction f as λΔt = f)."""


def law(
    estimate: PoseEstimate,
    *,
    run: RunState,
    params: ServoParams,
    T_reference: FloatArray,
    dt_s: float,
    bringing_in: bool,
) -> Law:
    """The law's error and gains for ``estimate``."""
    plan = run.plan
    T_seen = seen_pose(estimate)
    e = feature_error(T_seen, T_reference)
    error = pose_error(T_reference, T_seen)
    lambda_t, lambda_r = params.lambda_t, params.lambda_r
    if plan is not None:
        q = estimate.quality
        f = plan.step_fraction(icp_fitness=q.icp_fitness, changed=q.changed)
        if bringing_in:
            # A cut-off cloud's rotation is not to be trusted, its centroid lies
            # inward: translate toward the reference until the sample is all in view.
            e = np.concatenate([e[:3], np.zeros(3)])
            f = plan.params.step_fraction
        if f is not None:
            lambda_t = lambda_r = f / dt_s  # λΔt = f
    return Law(T_seen=T_seen, e=e, error=error, lambda_t=lambda_t, lambda_r=lambda_r)


def converge(run: RunState, seen: Seen, *, aim: Law) -> tuple[ServoStatus, bool, FloatArray | None]:
    """An accepted estimate's convergence: the status, whether the fast plan holds the
    platform still for its next scan, and the held scans' mean error to step by (a hold
    just ended; else None)."""
    plan = run.plan
    if plan is None:
        return run.tracker.update(aim.e, step_scale=run.last_scale), False, None
    plan.see(seen.estimate.points_mm)  # where the next window goes
    status = plan.update(
        aim.error,
        pattern=seen.pattern or run.own_pattern,
        step_scale=run.last_scale,
        feature_error=aim.e,
        free=seen.estimate.free,
    )
    return status, plan.hold, plan.held_mean_error()


# -- the record ---------------------------------------------------------------------------
def iteration_record(
    seen: Seen, judged: Judged, command: Command, *, time_s: float, rig_time_s: float
) -> IterationRecord:
    """record: the iteration's trace row (``time_s``, ``rig_time_s``: since the run began)."""
    q, T_seen = seen.estimate.quality, command.T_seen
    v_o, omega_o = command.v_o, command.omega_o
    verdict = judged.verdict
    return IterationRecord(
        iteration=seen.iteration,
        time_s=time_s,
        rig_time_s=rig_time_s,
        T_oct_sample=T_seen,
        error=command.error,
        v_c=deg(camera_twist_from_sample_twist(v_o, omega_o, T_seen[:3, 3])),
        sample_twist=deg(np.concatenate([v_o, omega_o])),
        move_translation_mm=command.move[0],
        move_rotation_deg=command.move[1],
        step_scale=command.move[2],
        robot_q=seen.q_before,
        n_points=judged.n_kept,
        n_pca_points=q.n_points,
        touches_fov_border=q.touches_fov_border,
        timings_s=seen.timings_s,
        innovation_mm=verdict.innovation_mm,
        innovation_deg=verdict.innovation_deg,
        rejected=not verdict.accepted,
        reanchored=verdict.reanchored,
        icp_fitness=q.icp_fitness,
        icp_rmse_mm=q.icp_rmse_mm,
        overlap_fraction=q.overlap_fraction,
        scale_change_pct=q.scale_change_pct,
        surface_offset_um=q.surface_offset_um,
        matched_reference_fraction=q.matched_reference_fraction,
        changed=q.changed,
        pattern=None if seen.pattern is None else seen.pattern.name,
        bringing_in=judged.bringing_in,
        match_share=q.match_share,
        reference_coverage=q.reference_coverage,
        failed_scan=judged.failed is not None,
        pose_std=q.pose_std,
        pose_cov=q.pose_cov,
        artefacts=artefact_fields(seen.estimate),
        site_tre_estimate_um=q.site_tre_estimate_um,
    )


def artefact_fields(estimate: PoseEstimate) -> dict[str, Any] | None:
    """The trace's ``artefacts``: the report's fields and its words (None: nothing found)."""
    report = estimate.artefacts
    if report is None or not report.found:
        return None
    return {**report.to_dict(), "words": report.words()}


# -- conversions -------------------------------------------------------------------------
def device_words(exc: DeviceError) -> str:
    """A device error as a job's reason, naming the device it came from."""
    hexapod = isinstance(exc, (HexapodFaultError, HexapodLimitError))
    return f"{'hexapod' if hexapod else 'scanner'}: {exc}"


def seen_pose(estimate: PoseEstimate) -> FloatArray:
    """The pose a record shows: the estimate's; for one that matched nothing (no pose), the
    cloud's own PCA frame, what the scan saw."""
    if estimate.quality.matched or estimate.T_oct_pca is None:
        return estimate.T_oct_sample
    return estimate.T_oct_pca


def compute_s(timings: dict[str, float]) -> float:
    """The pose estimate's and the control's seconds in an iteration's ``timings`` (estimate
    stages as ``estimate.total`` or bare ``total``); not the acquisition, which on a simulated
    rig is rendering, not the scanner's time."""
    estimate = timings.get("estimate.total", timings.get("total", 0.0))
    return max(float(estimate), 0.0) + max(float(timings.get("control", 0.0)), 0.0)


def deg(twist: FloatArray) -> FloatArray:
    """A twist (mm/s, rad/s) with its angular part in deg/s, for records and reports."""
    return np.concatenate([twist[:3], np.rad2deg(twist[3:])])


# -- the robot's reach ----------------------------------------------------------------------
def run_bound(
    run: RunState, *, method: Method, defined_deg: float = 0.0, defined_mm: float = 0.0
) -> EndBound | None:
    """The run's final error estimate and 95 % bound from its last scans (``settle``);
    ``defined_deg``, ``defined_mm``: the rotation and translation the last estimate's change
    reading cannot define."""
    free = None if run.estimate is None else run.estimate.free
    return records_bound(
        run.records,
        dt_s=run.limiter.dt_s,
        own_pattern=run.own_pattern.name,
        tol=(run.tracker.tol_t_mm, run.tracker.tol_r_deg),
        free=free,
        method=method,
        defined_deg=defined_deg,
        defined_mm=defined_mm,
    )


def reach_check(run: RunState, aim: Law, *, dt_s: float) -> Replacement | None:
    """At the first accepted estimate, before any motion: the whole correction checked
    against the workspace and the envelope (``reach``); what a person should do where it
    ends beyond them."""
    if run.reach_checked:
        return None
    run.reach_checked = True
    whole = 1.0 / dt_s  # λΔt = 1 on both: the whole error in one step
    v_o, omega_o = sample_twist(aim.e, lambda_t=whole, lambda_r=whole)
    try:
        blocked = run.limiter.correction_blocked(aim.T_seen, v_o, omega_o)
    except DeviceError as exc:
        raise JobEnds(JobState.FAILED, device_words(exc)) from exc
    if blocked is None:
        return None
    kind: RemedyKind = "home_robot" if blocked.from_home else "replace_sample"
    return Replacement.from_error(aim.error, why=blocked.words, kind=kind)


def command_end(run: RunState, seen: Seen, command: Command, *, method: Method) -> JobEnds | None:
    """How an accepted estimate's command ends the job, if it does: beyond the robot's reach,
    the convergence verdict (in words, with its remedy and a changed sample's words), or no
    step left on the way (the limits crossed mid-path: the same remedy as out of reach)."""
    if command.out_of_reach is not None:
        hand = command.out_of_reach
        return JobEnds(JobState.FAILED, hand.reason(), replacement=hand)
    if command.status != "running":
        why = run.tracker.why if run.plan is None else run.plan.why
        defined_deg = rotation_defined_deg(seen.estimate.quality)
        defined_mm = translation_defined_mm(seen.estimate.quality)
        bound = run_bound(run, method=method, defined_deg=defined_deg, defined_mm=defined_mm)
        tol = (run.tracker.tol_t_mm, run.tracker.tol_r_deg)
        defined = defined_deg <= tol[1] and defined_mm <= tol[0]
        unvouched = command.status == "converged" and not vouches(bound, tol=tol)
        if unvouched and defined and run.extra_scans < EXTRA_SCANS:
            run.extra_scans += 1  # another scan narrows the bound (the steps since are in it)
            return None
        ended, why = end_state(
            command.status,
            why,
            bound=bound,
            tol=tol,
            method=method,
            defined_deg=defined_deg,
            defined_mm=defined_mm,
        )
        changed = change_words(seen.estimate.quality)  # a changed sample's verdict says so
        why = why if changed is None else f"{why}; {changed}"
        return JobEnds(ended, why)
    if command.move[2] == 0.0 and not command.hold:
        T_oct_sample, v_o, omega_o = seen.estimate.T_oct_sample, command.v_o, command.omega_o
        limiter = run.limiter
        why = limiter.blocked_words(T_oct_sample, v_o, omega_o, remedy=False)
        return JobEnds(
            JobState.FAILED,
            limiter.blocked_words(T_oct_sample, v_o, omega_o),
            replacement=Replacement.from_error(command.error, why=why),
        )
    return None


def with_artefacts(state: JobState, reason: str, estimate: PoseEstimate | None) -> str:
    """A failed job's reason with what its last scan showed besides the sample (issue 21,
    point 4: the artefact named, with its remedy), unless the reason says it already."""
    report = None if estimate is None else estimate.artefacts
    words = None if report is None else report.words()
    if state != JobState.FAILED or words is None or words in reason:
        return reason
    return f"{reason}; the last scan showed {words}"
