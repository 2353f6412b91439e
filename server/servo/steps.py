"""What the servo loop's steps (``ServoLoop``: observe → judge → command → move → record)
carry: the run's state, what each step hands the next, how a run starts, the iteration's
record and the conversions it needs (the command step is ``command``, a run's end
``ending``)."""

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
from server.estimation.estimator import PoseEstimate
from server.estimation.icp import ReferenceModel
from server.geometry.transforms import FloatArray
from server.servo.bound import EndBound
from server.servo.convergence import ConvergenceTracker, ServoStatus
from server.servo.cover_tilt import CoverTilt
from server.servo.law import camera_twist_from_sample_twist
from server.servo.moves import Move, MoveLimiter
from server.servo.params import JobState, ServoParams
from server.servo.reach import Replacement
from server.servo.records import IterationRecord
from server.servo.safety import EstimateGate, GateVerdict, SafetyEnvelope
from server.servo.strategy import FastPlan
from server.servo.whole_view import FieldLook


class JobEnds(Exception):
    """A step ends the job: how, and why in words (``ServoLoop`` ends it so); with what a
    person should do to the sample where the robot cannot correct it, or to the cover whose
    reflection blanks it; ``unbounded``: a failed verdict whose scans were too few to say how
    close (``settle.Ended``)."""

    def __init__(
        self,
        state: JobState,
        reason: str,
        *,
        replacement: Replacement | None = None,
        cover_tilt: CoverTilt | None = None,
        unbounded: bool = False,
    ) -> None:
        super().__init__(reason)
        self.state: JobState = state
        self.reason = reason
        self.replacement = replacement
        self.cover_tilt = cover_tilt
        self.unbounded = unbounded
        """The verdict found too few scans to say how close: the result reports no bound."""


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
    cover_R_oct_sample: FloatArray | None = None
    """The sample's rotation (oct frame) as estimated where ``cover`` was seen: the cover's
    normal in the sample's frame, which it keeps as it rides on the platform."""
    layer_um: float | None = None
    """An unseen glass's delay (µm) the estimator took off a scan of this run, read by the
    platform beneath it (``PoseQuality.unseen_layer_um``): a later scan on the reference's grid
    that reads no platform cannot take it off, and is not used (``judge.cover_problem``)."""
    floor: Interface | None = None
    """A glass floor under the sample (a dish's bottom) this run has seen: the platform
    beneath it reads deeper through its glass, which says nothing of a cover over the sample
    (``judge.unseen_layer``)."""
    reach_checked: bool = False
    """Whether the whole correction was checked against the robot's limits (once, at the
    first accepted estimate, before any motion)."""
    reference_model: ReferenceModel | None = None
    """The reference's cloud (``whole_view``: is the whole sample inside a window?)."""
    field: FieldLook | None = None
    """The last used full-field scan (coarse or full pattern): what a window's verdict needs
    of the field beyond it (``whole_view``)."""
    window_words: str | None = None
    """Why the last window could not stand for a full scan (None: it could, or none yet)."""
    reference_points: int | None = None
    """Points of the reference's kept cloud (``Reference.n_points``): what a scan's kept
    cloud is weighed against to tell a dim session (``dim``)."""
    extra_scans: int = 0
    """Scans taken at rest after a ``converged`` verdict that its bound did not vouch for
    (``settle.EXTRA_SCANS`` at most: the bound narrows with the scans)."""
    bound: tuple[tuple[object, ...], EndBound | None, object] | None = None
    """The last bound made of the run's scans, what it was made of and the estimate it was
    made with (``ending.run_bound``: the job's end makes it once, for its verdict and its
    result; the estimate kept so that the key's ``id`` of it stays its own)."""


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
    T_oct_platform: FloatArray | None = None
    """The platform's pose before the scan (the hand-eye estimate times the hexapod's
    reported pose; None: not known): the sample's pose on it (``whole_view``)."""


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
    safety: SafetyEnvelope = SafetyEnvelope(),
) -> FastPlan | None:
    """The fast strategy's plan (None: the paper strategy); ``safety``: the rig's bound on
    its calibration (what a step may leave of an error)."""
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
        calibration=(safety.calibration_error_deg, safety.calibration_error_mm),
    )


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
        table_um=None if seen.estimate.artefacts is None else seen.estimate.artefacts.table_um,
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
