"""The servo loop's ``command`` step: the law's twist toward the reference (``law``), the
convergence verdict of an accepted estimate (``converge``: the paper's tracker or the fast
plan, a window's whole-view verdict), the whole correction checked once against the robot's
reach (``reach_check``), and the robot's step within the limits (``command``)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from server.devices.interfaces import DeviceError
from server.devices.presets import RegionPattern
from server.estimation.estimator import PoseEstimate
from server.estimation.free_reading import FreeReading
from server.geometry.transforms import FloatArray, pose_error
from server.servo.convergence import ServoStatus
from server.servo.law import Gain, feature_error, sample_twist
from server.servo.moves import Blocked, Move, moved_cloud, step_shares, whole_step
from server.servo.params import JobState, ServoParams
from server.servo.reach import RemedyKind, Replacement
from server.servo.steps import Command, JobEnds, Judged, RunState, Seen, device_words, seen_pose
from server.servo.told import told_error, told_feature, untold_reach_words
from server.servo.whole_view import field_look, window_problem


def command(
    run: RunState,
    seen: Seen,
    judged: Judged,
    *,
    params: ServoParams,
    T_reference: FloatArray,
    dt_s: float,
    stopped: Callable[[], bool],
) -> Command:
    """command: the law's twist toward the reference, the convergence verdict of an
    accepted estimate, the robot's step within the limits, and from it the gate's
    prediction of the next estimate (``stopped``: whether a stop has reached the loop; the
    loop books the compute on the rig clock)."""
    estimate, used = seen.estimate, judged.verdict.accepted and not judged.bringing_in
    aim = law(
        estimate,
        run=run,
        params=params,
        T_reference=T_reference,
        dt_s=dt_s,
        bringing_in=judged.bringing_in,
    )
    v_o, omega_o = sample_twist(aim.e, lambda_t=aim.lambda_t, lambda_r=aim.lambda_r)
    status: ServoStatus = "running"
    hold = False  # the fast plan's verification: the platform stays still for a scan
    if used:
        run.last_error = aim.error
        status, hold, e_held = converge(run, seen, aim=aim)
        if e_held is not None:  # a hold ended: step by the held scans' mean
            v_o, omega_o = sample_twist(e_held, lambda_t=aim.lambda_t, lambda_r=aim.lambda_r)
    free = estimate.free
    out_of_reach = (
        reach_check(run, aim, dt_s=dt_s, free=free) if used and status == "running" else None
    )
    done = (
        status != "running" or stopped() or not judged.verdict.accepted or out_of_reach is not None
    )
    move: Move = (np.zeros(3), np.zeros(3), 0.0)
    if not done and not hold:
        try:
            move = run.limiter.step(estimate.T_oct_sample, v_o, omega_o)
        except DeviceError as exc:  # the hexapod's pose, for the step's limits
            raise JobEnds(JobState.FAILED, device_words(exc)) from exc
    if used and run.plan is not None and not done and not hold:
        run.plan.stepped(
            whole=whole_step(aim.lambda_t, aim.lambda_r, move, dt_s=dt_s),
            points_after_mm=moved_cloud(estimate, move, v_o, omega_o, dt_s=dt_s),
            shares=step_shares(aim.lambda_t, aim.lambda_r, move, dt_s=dt_s),
        )
    if judged.bringing_in:
        run.gate.forget()
    if used:
        run.previous, run.last_scale = estimate.T_oct_sample, move[2]
        run.gate.predict(
            run.previous,
            centroid_step_mm=move[2] * v_o * dt_s,
            rotation_step_rad=move[2] * omega_o * dt_s,
            cov=estimate.quality.pose_cov,
        )
    seen.timings_s["control"] = time.perf_counter() - judged.control_t0_s
    return Command(
        T_seen=aim.T_seen,
        error=aim.error,
        v_o=v_o,
        omega_o=omega_o,
        status=status,
        hold=hold,
        done=done,
        move=move,
        out_of_reach=out_of_reach,
        settled=run.plan is None or not run.plan.steers_next(),
    )


def _blocked_by(
    run: RunState, T_seen: FloatArray, e: FloatArray, *, whole: float
) -> Blocked | None:
    """The limits the correction ``e`` (the law's feature error) in one step crosses."""
    v_o, omega_o = sample_twist(e, lambda_t=whole, lambda_r=whole)
    try:
        return run.limiter.correction_blocked(T_seen, v_o, omega_o)
    except DeviceError as exc:
        raise JobEnds(JobState.FAILED, device_words(exc)) from exc


# -- the law and convergence --------------------------------------------------------------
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
    if run.previous is not None and not np.all(np.isfinite(T_seen)):
        # A window that found no point (retaken on the full pattern: ``judge``) has no pose:
        # its record keeps the last one used (θu of a NaN matrix raises: the ant under a
        # coverslip tilted 3° once had a window with none, and the demo stopped).
        T_seen = run.previous
    e = feature_error(T_seen, T_reference)
    error = pose_error(T_reference, T_seen)
    lambda_t, lambda_r = params.lambda_t, params.lambda_r
    if plan is not None:
        q = estimate.quality
        f = plan.step_fraction(icp_fitness=q.icp_fitness, changed=q.fits_change)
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
    whole = _whole_view(run, seen)
    status = plan.update(
        aim.error,
        pattern=seen.pattern or run.own_pattern,
        step_scale=run.last_scale,
        feature_error=aim.e,
        free=seen.estimate.free,
        whole_view=whole,
    )
    return status, plan.hold, plan.held_mean_error()


def _whole_view(run: RunState, seen: Seen) -> bool:
    """Whether this used scan is a window that carries a full scan's evidence; a full-field
    scan is kept for the windows after it (``whole_view``)."""
    plan, pattern = run.plan, seen.pattern
    if plan is None:
        return False
    if not isinstance(pattern, RegionPattern) or not plan.is_window(pattern):
        run.field = field_look(seen.estimate, T_oct_platform=seen.T_oct_platform)
        return False
    run.window_words = window_problem(
        seen.estimate,
        window=pattern,
        reference=run.reference_model,
        field=run.field,
        T_oct_platform=seen.T_oct_platform,
    )
    return run.window_words is None


def reach_check(
    run: RunState, aim: Law, *, dt_s: float, free: FreeReading | None = None
) -> Replacement | None:
    """At the first accepted estimate, before any motion: the whole correction checked
    against the workspace and the envelope (``reach``); what a person should do where it
    ends beyond them, on the DoF the reference's shape tells (``told``: the job ends with
    no hand remedy where only the untold part crosses the limits)."""
    if run.reach_checked:
        return None
    run.reach_checked = True
    whole = 1.0 / dt_s  # λΔt = 1 on both: the whole error in one step
    blocked = _blocked_by(run, aim.T_seen, aim.e, whole=whole)
    if blocked is None:
        return None
    kind: RemedyKind = "home_robot" if blocked.from_home else "replace_sample"
    if free is not None and kind == "replace_sample":
        hand = Replacement.from_error(told_error(aim.error, free), why=blocked.words)
        told = told_feature(aim.e, free)
        if hand.asks_nothing() or _blocked_by(run, aim.T_seen, told, whole=whole) is None:
            turn = float(np.linalg.norm(aim.error[3:]))
            shift = float(np.linalg.norm(aim.error[:3]))
            words = untold_reach_words(free, turn_deg=turn, shift_mm=shift)
            raise JobEnds(JobState.FAILED, words)
        return hand
    return Replacement.from_error(aim.error, why=blocked.words, kind=kind)
