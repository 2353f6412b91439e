"""The closed loop: acquire → estimate → control → move, headless and stoppable.

One object, `ServoLoop`, used by the CLI demo and by the server's background task. It talks
only to the device ports (`OctScanner`, `Hexapod`, and the `RigClock` they keep) and to
the controller's own hand-eye estimate ``T_oct_base``: it never knows whether the devices are
simulated.

Two times per iteration: ``time_s``, this computer's wall time (on a simulated rig that
includes rendering the volumes, and not the rig's waits), and ``rig_time_s``, the rig clock:
what a real rig spends — acquisitions, the pose estimate and control, moves and settling.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from server.devices.clock import rig_clock_of
from server.devices.interfaces import (
    DeviceError,
    Hexapod,
    HexapodFaultError,
    HexapodLimitError,
    OctScanner,
    RigClock,
    Volume,
    scan_patterns,
    takes_regions,
)
from server.devices.presets import ScanPreset
from server.estimation.estimator import PoseEstimate, PoseEstimator, change_words
from server.estimation.verify import border_words, scan_problem
from server.geometry.transforms import FloatArray, apply_T, pose_error
from server.servo.convergence import remedy
from server.servo.law import (
    ConvergenceTracker,
    camera_twist_from_sample_twist,
    feature_error,
    limited_pivot_motion,
    sample_twist,
)
from server.servo.params import JobState, Method, ResolvedParams, ServoParams
from server.servo.safety import EstimateGate, GateVerdict, SafetyEnvelope
from server.servo.strategy import FastPlan, ascans

__all__ = [
    "IterationRecord",
    "JobState",
    "Method",
    "Reference",
    "ServoLoop",
    "ServoParams",
    "ServoResult",
    "platform_plane_hint",
]


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """What one iteration saw and did (the job's trace)."""

    iteration: int
    time_s: float
    """Compute wall seconds since the loop started."""
    rig_time_s: float
    """Rig seconds since the loop started, at the end of the iteration (its acquisition,
    estimate and control, move and settling included)."""
    T_oct_sample: FloatArray
    """Estimated sample pose (4x4, mm); for a scan that matched nothing (``failed_scan``) the
    cloud's own PCA frame: what it saw, not a pose of the sample."""
    error: FloatArray
    """Feature error with the paper's sign, reference − current (mm x3, deg x3)."""
    v_c: FloatArray
    """The paper's equivalent scanner twist (mm/s x3, deg/s x3) in the oct frame (Fig. 9)."""
    sample_twist: FloatArray
    """Commanded sample twist (v_o mm/s, ω_o deg/s) in the oct frame, before saturation."""
    move_translation_mm: FloatArray
    """Pivot displacement commanded to the hexapod, base frame (zero on the last iteration)."""
    move_rotation_deg: FloatArray
    """Rotation commanded about the pivot, base frame (θu, deg)."""
    step_scale: float
    """Factor (≤ 1) applied to the step by velocity saturation and workspace clipping."""
    robot_q: FloatArray
    """Hexapod axis positions before the move (X Y Z mm, U V W deg)."""
    n_points: int
    """Surface points kept from this C-scan (the cloud a biopsy would store: its n_points)."""
    touches_fov_border: bool
    timings_s: dict[str, float]
    """Stage timings: acquire, the estimator's stages, control, move."""
    innovation_mm: float = 0.0
    """Distance of the estimated centroid from where the last step should have put it."""
    innovation_deg: float = 0.0
    """Angle between the estimated orientation and its prediction."""
    rejected: bool = False
    """The estimate lay beyond what the step and the measured noise explain: not servoed to
    (no move, not counted for convergence); the volume is taken again."""
    reanchored: bool = False
    """Accepted off its prediction: the rejected estimates before it agreed with it."""
    icp_fitness: float | None = None
    """The estimate's registration (``PoseQuality``; None for ``pca``): ICP's fitness,"""
    icp_rmse_mm: float | None = None
    """its residual,"""
    overlap_fraction: float | None = None
    """the share of the current cloud kept by the trimmed scale fit,"""
    scale_change_pct: float | None = None
    """the sample's size change against the reference (%),"""
    surface_offset_um: float | None = None
    """how far its surface lies beneath the reference's (µm: a layer lost),"""
    matched_reference_fraction: float | None = None
    """the share of the reference surface matched,"""
    changed: bool = False
    """and whether the sample looks changed since its reference."""
    pattern: str | None = None
    """The scan pattern of this iteration's C-scan (``strategy="fast"``; None: the
    scanner's configured grid)."""
    bringing_in: bool = False
    """The sample touched the field of view's border: a translation toward the reference
    brought it in (``fast``), not judged for convergence."""
    n_pca_points: int | None = None
    """Of ``n_points``, those the PCA estimate used (without the detail kept for ICP)."""
    match_share: float | None = None
    """The share of the cloud on the reference's surface, mapped by the estimate (``verify``),"""
    reference_coverage: float | None = None
    """and the share of the reference seen again."""
    failed_scan: bool = False
    """The scan matched nothing of the reference, or too little for a verdict near it (or
    touching the field of view's border there): not used (no move, not judged), taken again;
    ``max_rejections`` in a row fail the job."""


@dataclasses.dataclass(frozen=True)
class ServoResult:
    state: JobState
    reason: str
    iterations: int
    final_error: FloatArray | None
    """Last feature error (paper's sign, mm and deg)."""
    final_estimate: PoseEstimate | None
    followup_volume: Volume | None
    followup_estimate: PoseEstimate | None
    records: list[IterationRecord]
    wall_s: float
    """Compute wall seconds of the whole run."""
    rig_time_s: float = 0.0
    """Rig seconds of the whole run, the follow-up acquisition included."""


@dataclasses.dataclass(frozen=True)
class Reference:
    """What the loop servoes to: the reference biopsy's pose and, for ICP, its model."""

    T_oct_sample: FloatArray
    estimator: PoseEstimator
    """Configured for the reference (method, segmentation parameters, reference cloud)."""
    n_points: int | None = None
    """Points of the reference's segmented cloud (to tell a lost sample)."""


def platform_plane_hint(
    T_oct_base_estimate: npt.ArrayLike, T_base_platform: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The platform's top plane (a point and its unit normal) in the oct frame, as the
    controller believes it: from its hand-eye estimate and the hexapod's reported pose."""
    T_oct_platform = np.asarray(T_oct_base_estimate, float) @ np.asarray(T_base_platform, float)
    return T_oct_platform[:3, 3].copy(), T_oct_platform[:3, 2].copy()


class ServoLoop:
    """Runs one repositioning, headless. ``run()`` blocks; ``stop()`` may come from any
    thread and halts the robot within one control step."""

    def __init__(
        self,
        *,
        scanner: OctScanner,
        hexapod: Hexapod,
        T_oct_base_estimate: npt.ArrayLike,
        reference: Reference,
        params: ServoParams | ResolvedParams = ServoParams(),
        safety: SafetyEnvelope = SafetyEnvelope(),
        clock: RigClock | None = None,
    ) -> None:
        self.scanner = scanner
        self.hexapod = hexapod
        self.clock = rig_clock_of((scanner, hexapod)) if clock is None else clock
        """The rig clock (the devices', else the wall clock)."""
        self.T_oct_base = np.asarray(T_oct_base_estimate, dtype=np.float64)
        self.reference = reference
        # Resolved once (the server resolves them against ``safety`` when the job starts);
        # ValueError (in words) for gains the rig can't take.
        resolved = params if isinstance(params, ResolvedParams) else params.resolve(safety)
        self.params, self.dt_s = resolved.params, resolved.dt_s
        self.safety = safety
        self._q_start: FloatArray | None = None
        self._stop = threading.Event()
        self._stop_reason = ""
        self._emergency = False
        self._ending = threading.Lock()
        """Orders ``stop()`` against the loop's end: an orderly stop that arrives after the
        end must not fault a robot no loop will clear."""
        self._subscribers: list[Callable[[IterationRecord], None]] = []
        self.state: JobState = "queued"

    def subscribe(self, callback: Callable[[IterationRecord], None]) -> None:
        """Call ``callback(record)`` after every iteration (from the loop's thread)."""
        self._subscribers.append(callback)

    def stop(
        self, reason: str = "stopped by operator", *, emergency: bool = False, halt: bool = True
    ) -> bool:
        """Ask the loop to end: from here it begins no scan and no move (the checks and the
        flag are ordered by one lock), and a stop that came before its end ends it
        ``stopped`` (no follow-up is taken). The robot halts now (a move in progress is cut
        short) unless ``halt`` is False (the caller halts it itself); after an emergency stop
        the hexapod stays faulted until an operator clears it. An orderly stop of a loop that
        has already ended leaves the robot alone (the store writer's failure callback can come
        after the end); an emergency stop always halts it. Returns whether the stop reached
        the loop before its end (False: the loop had already ended, ``state`` says how; the
        stop did not end it)."""
        with self._ending:
            ended = self.state not in ("queued", "running")
            if not ended:
                self._stop_reason = reason
            self._emergency = self._emergency or emergency
            self._stop.set()
            if halt and (emergency or not ended):
                self.hexapod.stop()
            return not ended

    def _may_begin(self) -> bool:
        """Whether the loop may begin a scan or a move: not once a stop has reached it (the
        same lock as ``stop``, so that no scan or move begins after a stop was told it ended
        the loop)."""
        with self._ending:
            return not self._stop.is_set()

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> ServoResult:
        p = self.params
        t0 = time.perf_counter()
        rig_t0 = self.clock.now_s()
        self.state = "running"
        tol_t_mm, tol_r_deg = p.tolerances()
        tracker = ConvergenceTracker(
            tol_t_mm=tol_t_mm,
            tol_r_deg=tol_r_deg,
            k=p.k_converged,
            k_grow=p.k_diverging,
            criterion=p.convergence,
            contraction=p.contraction(self.dt_s),
        )
        gate = EstimateGate(
            envelope=self.safety,
            hard_mm=p.max_jump_mm,
            hard_deg=p.max_jump_deg,
            max_rejections=p.max_rejections,
        )
        min_points = p.min_points
        if self.reference.n_points is not None:
            min_points = max(min_points, int(p.min_point_fraction * self.reference.n_points))
        records: list[IterationRecord] = []
        failed_scans = 0  # in a row: matched nothing, or too little near the goal
        previous: FloatArray | None = None  # the last accepted estimate
        estimate: PoseEstimate | None = None
        last_error: FloatArray | None = None
        last_scale = 1.0
        try:
            self._q_start = np.asarray(self.hexapod.q(), dtype=np.float64)
        except DeviceError as exc:
            self.state = "failed"
            return self._unstarted(f"hexapod: {exc}", t0=t0, rig_t0=rig_t0)
        self._patterns, self._own_pattern = self._scan_patterns()
        plan = self._fast_plan(tol_t_mm, tol_r_deg)

        def end(state: JobState, reason: str) -> ServoResult:
            with self._ending:
                if self._stop.is_set() and state == "converged":
                    # A stop reached the loop before this end (between the last look at the
                    # flag and here): it was told it stopped the job, so it has; no follow-up.
                    state, reason = "stopped", f"{self._stop_reason} (as it converged: {reason})"
                self.state = state
                if self._stop.is_set() and not self._emergency:
                    # An orderly stop (whatever the loop ended with: it may have come just as
                    # it converged): the move was cut short, the robot may move again.
                    # Cleared here, in the loop's thread, so that it cannot race the halting
                    # move, and under the lock, so that no orderly stop faults it after.
                    try:
                        self.hexapod.clear_fault()
                    except DeviceError as exc:  # e.g. a lost link: it stays faulted, and says so
                        reason = f"{reason}; the hexapod stays faulted: {exc}"
            followup_volume = followup_estimate = None
            if state == "converged" and p.acquire_followup:
                try:
                    followup_volume, followup_estimate = self._acquire_and_estimate(previous)
                    self.clock.advance(_compute_s(followup_estimate.timings_s))
                except DeviceError as exc:
                    state, reason = "failed", f"follow-up acquisition failed: {exc}"
                    self.state = state
                else:
                    words = scan_problem(
                        followup_estimate.quality,
                        followup_estimate.points_mm,
                        grid=self._own_pattern,
                    )
                    if words is not None:  # matched nothing: no pose to store, unconfirmed
                        state, reason = "failed", f"the follow-up scan: {words}"
                        self.state = state
            return ServoResult(
                state=state,
                reason=reason,
                iterations=len(records),
                final_error=last_error,
                final_estimate=estimate,
                followup_volume=followup_volume,
                followup_estimate=followup_estimate,
                records=records,
                wall_s=time.perf_counter() - t0,
                rig_time_s=self.clock.now_s() - rig_t0,
            )

        for iteration in range(p.max_iterations):
            if not self._may_begin():
                return end("stopped", self._stop_reason)
            timings: dict[str, float] = {}
            pattern = None if plan is None else plan.pattern()
            try:
                q_before = np.asarray(self.hexapod.q(), dtype=np.float64)
            except DeviceError as exc:
                return end("failed", f"hexapod: {exc}")
            try:
                t_acq = time.perf_counter()
                if pattern is None or pattern == self._own_pattern:
                    volume = self.scanner.acquire()
                else:
                    volume = self.scanner.acquire_pattern(pattern)  # type: ignore[attr-defined]
                timings["acquire"] = time.perf_counter() - t_acq
                estimate = self._estimate(volume, previous)  # the hexapod's pose: its plane
            except DeviceError as exc:
                return end("failed", _device_words(exc))
            timings.update({f"estimate.{k}": v for k, v in estimate.timings_s.items()})
            q = estimate.quality
            need = min_points
            window = plan is not None and plan.is_window(pattern)
            if pattern is not None and pattern != self._own_pattern and not window:
                # The reference's share, on a grid with fewer A-scans: as many fewer points.
                share = ascans(pattern) / ascans(self._own_pattern)
                need = max(p.min_points, int(min_points * share))
            # Like with like: the reference's n_points counts its kept cloud (with the detail
            # for ICP), so the current scan's kept cloud is what is compared, not its PCA share.
            n_kept = len(estimate.points_mm)
            # A window that cut the sample off or missed it: its fault, not the sample's (the
            # full pattern, next, tells).
            cut_off = window and (q.touches_fov_border or n_kept < need)
            if n_kept < need and not cut_off:
                return end("failed", f"too few points: {n_kept} < {need} (sample lost?)")
            bringing_in = retake = False
            failed = None if cut_off else self._failed_scan(estimate, pattern, plan)
            if cut_off:
                assert plan is not None
                retake = True  # the window cut the sample off: the full pattern next, no step
                plan.window_cut()
            elif failed is not None:
                retake = True  # matched nothing, or too little near the goal: taken again
            elif q.touches_fov_border:
                if plan is None:
                    return end(
                        "failed", border_words(estimate.points_mm, pattern or self._own_pattern)
                    )
                # Far from the reference, a cut-off cloud is brought into view; near it, the
                # view is the reference's own (whose cloud may touch the border too).
                offset_mm = estimate.T_oct_sample[:3, 3] - self.reference.T_oct_sample[:3, 3]
                bringing_in = float(np.linalg.norm(offset_mm)) > plan.params.bring_in_beyond_mm

            t_ctl = time.perf_counter()
            verdict = (
                _RETAKE
                if retake
                else _BRING_IN
                if bringing_in
                else gate.judge(estimate.T_oct_sample)
            )
            T_seen = _seen_pose(estimate)
            e = feature_error(T_seen, self.reference.T_oct_sample)
            error = pose_error(self.reference.T_oct_sample, T_seen)
            lambda_t, lambda_r = p.lambda_t, p.lambda_r
            if plan is not None:
                f = plan.step_fraction(icp_fitness=q.icp_fitness, changed=q.changed)
                if bringing_in:
                    # A cut-off cloud's rotation is not to be trusted, its centroid lies
                    # inward: translate toward the reference until the sample is all in view.
                    e = np.concatenate([e[:3], np.zeros(3)])
                    f = plan.params.step_fraction
                if f is not None:
                    lambda_t = lambda_r = f / self.dt_s  # λΔt = f
            v_o, omega_o = sample_twist(e, lambda_t=lambda_t, lambda_r=lambda_r)
            status = "running"
            hold = False  # the fast plan's verification: the platform stays still for a scan
            if verdict.accepted and not bringing_in:
                last_error = error
                if plan is not None:
                    plan.see(estimate.points_mm)  # where the next window goes
                    status = plan.update(
                        error,
                        pattern=pattern or self._own_pattern,
                        step_scale=last_scale,
                        feature_error=e,
                    )
                    hold = plan.hold
                    e_held = plan.held_mean_error()  # a hold ended: step by the held scans' mean
                    if e_held is not None:
                        v_o, omega_o = sample_twist(e_held, lambda_t=lambda_t, lambda_r=lambda_r)
                else:
                    status = tracker.update(e, step_scale=last_scale)
            done = status != "running" or self._stop.is_set() or not verdict.accepted
            move_t, move_r, scale = np.zeros(3), np.zeros(3), 0.0
            if not done and not hold:
                try:
                    move_t, move_r, scale = self._step(estimate.T_oct_sample, v_o, omega_o)
                except DeviceError as exc:  # the hexapod's pose, for the step's limits
                    return end("failed", _device_words(exc))
            if bringing_in:
                gate.forget()
            if verdict.accepted and not bringing_in:
                previous = estimate.T_oct_sample
                gate.predict(
                    previous,
                    centroid_step_mm=scale * v_o * self.dt_s,
                    rotation_step_rad=scale * omega_o * self.dt_s,
                )
                last_scale = scale
            timings["control"] = time.perf_counter() - t_ctl
            # The rig waits for the computer (a simulated clock counts it; a wall clock has).
            self.clock.advance(_compute_s(timings))

            # The move returns once the platform has settled (the port's contract, and the
            # rig clock's cost): the next acquisition sees a still sample.
            t_move = time.perf_counter()
            fault: str | None = None
            if not done and scale > 0.0 and self._may_begin():
                try:
                    self.hexapod.move_relative(translation_mm=move_t, rotation_deg=move_r)
                except HexapodLimitError as exc:
                    fault = f"hexapod limit: {exc}"
                except DeviceError as exc:
                    fault = f"hexapod: {exc}"
            timings["move"] = time.perf_counter() - t_move
            record = IterationRecord(
                iteration=iteration,
                time_s=time.perf_counter() - t0,
                rig_time_s=self.clock.now_s() - rig_t0,
                T_oct_sample=T_seen,
                error=error,
                v_c=_deg(camera_twist_from_sample_twist(v_o, omega_o, T_seen[:3, 3])),
                sample_twist=_deg(np.concatenate([v_o, omega_o])),
                move_translation_mm=move_t,
                move_rotation_deg=move_r,
                step_scale=scale,
                robot_q=q_before,
                n_points=n_kept,
                n_pca_points=q.n_points,
                touches_fov_border=q.touches_fov_border,
                timings_s=timings,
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
                pattern=None if pattern is None else pattern.name,
                bringing_in=bringing_in,
                match_share=q.match_share,
                reference_coverage=q.reference_coverage,
                failed_scan=failed is not None,
            )
            records.append(record)
            for callback in self._subscribers:
                callback(record)
            if self._stop.is_set():
                return end("stopped", self._stop_reason)
            if fault is not None:
                return end("failed", fault)
            failed_scans = failed_scans + 1 if failed is not None else 0
            if failed_scans >= p.max_rejections:
                return end("failed", f"{failed_scans} scans in a row not used: {failed}")
            if not verdict.accepted:
                if verdict.hard or verdict.give_up:
                    return end("failed", verdict.words(p.max_rejections))
                continue
            if status != "running":
                why = tracker.why if plan is None else plan.why
                if status != "converged":
                    why = f"{why}; {remedy(status, method=p.method)}"
                changed = change_words(q)  # a verdict on a changed sample says so (issue 9)
                why = why if changed is None else f"{why}; {changed}"
                return end("converged" if status == "converged" else "failed", why)
            if scale == 0.0 and not hold:
                return end("failed", self._blocked_words(estimate.T_oct_sample, v_o, omega_o))
        return end("failed", f"not converged after {p.max_iterations} iterations")

    # -- pieces -----------------------------------------------------------------------------
    def _unstarted(self, reason: str, *, t0: float, rig_t0: float) -> ServoResult:
        """The result of a run that failed before its first scan."""
        return ServoResult(
            state="failed",
            reason=reason,
            iterations=0,
            final_error=None,
            final_estimate=None,
            followup_volume=None,
            followup_estimate=None,
            records=[],
            wall_s=time.perf_counter() - t0,
            rig_time_s=self.clock.now_s() - rig_t0,
        )

    def _scan_patterns(self) -> tuple[tuple[ScanPreset, ...], ScanPreset]:
        """The scanner's patterns and its configured grid (the reference's, which the verdict
        needs), looked up once a run: they do not change while it runs."""
        patterns = scan_patterns(self.scanner)
        own = (
            patterns[0]
            if patterns
            else ScanPreset("configured", self.scanner.shape, self.scanner.voxel_size_um)
        )
        return patterns or (own,), own

    def _fast_plan(self, tol_t_mm: float, tol_r_deg: float) -> FastPlan | None:
        if self.params.strategy != "fast":
            return None
        return FastPlan(
            patterns=self._patterns,
            reference_pattern=self._own_pattern,
            tol_t_mm=tol_t_mm,
            tol_r_deg=tol_r_deg,
            params=self.params.fast,
            regions=takes_regions(self.scanner),
        )

    def _estimate(self, volume: Volume, previous: FloatArray | None) -> PoseEstimate:
        hint = platform_plane_hint(self.T_oct_base, self.hexapod.T_base_platform())
        return self.reference.estimator.estimate(
            volume, platform_plane_hint=hint, previous_T_oct_sample=previous
        )

    def _failed_scan(
        self, estimate: PoseEstimate, pattern: ScanPreset | None, plan: FastPlan | None
    ) -> str | None:
        """Why this scan cannot be used, in words (None: it can; ``verify.scan_problem``)."""
        grid = pattern or self._own_pattern
        on_grid = grid == self._own_pattern or (plan is not None and plan.is_window(pattern))
        return scan_problem(
            estimate.quality,
            estimate.points_mm,
            T_oct_sample=estimate.T_oct_sample,
            T_reference=self.reference.T_oct_sample,
            tolerances=self.params.tolerances(),
            grid=grid,
            on_reference_grid=on_grid,
            used_at_border_within_mm=None if plan is None else plan.params.bring_in_beyond_mm,
            params=self.params.verify,
        )

    def _acquire_and_estimate(self, previous: FloatArray | None) -> tuple[Volume, PoseEstimate]:
        volume = self.scanner.acquire()
        return volume, self._estimate(volume, previous)

    def _step(
        self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """One control step for the robot: to the base frame about the pivot, saturated to the
        velocity limits and to the rig's largest step (per step, whatever Δt), then shortened
        until the target is inside both the workspace and the safety envelope around the start
        pose. All of it scales the twist, not the pivot step, so the centroid stays on its
        straight line."""
        pivot_oct = apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0]
        limits, safety = self.hexapod.limits, self.safety

        def step(f: float) -> tuple[FloatArray, FloatArray, float]:
            t, r, s = limited_pivot_motion(
                v_o=f * v_o,
                omega_o=f * omega_o,
                dt_s=self.dt_s,
                centroid_oct_mm=T_oct_sample[:3, 3],
                pivot_oct_mm=pivot_oct,
                R_oct_base=self.T_oct_base[:3, :3],
                max_speed_mm_s=min(limits.max_speed_mm_s, safety.max_step_mm / self.dt_s),
                max_speed_deg_s=min(limits.max_speed_deg_s, safety.max_step_deg / self.dt_s),
            )
            return t, r, f * s  # the twist's whole factor

        move = step(1.0)
        if self._allowed(move):
            return move
        lo, hi = 0.0, 1.0  # bisection on the twist's factor: the largest step inside
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self._allowed(step(mid)) else (lo, mid)
        if lo < 1e-3:
            return np.zeros(3), np.zeros(3), 0.0
        return step(lo)

    def _target(self, move: tuple[FloatArray, FloatArray, float]) -> FloatArray:
        return self.hexapod.q_after_relative(translation_mm=move[0], rotation_deg=move[1])

    def _allowed(self, move: tuple[FloatArray, FloatArray, float]) -> bool:
        q = self._target(move)
        assert self._q_start is not None
        return self.hexapod.limits.contains(q) and self.safety.contains(q, self._q_start)

    def _blocked_words(self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray) -> str:
        """Why no step could be taken, and what to do, in words."""
        move = limited_pivot_motion(
            v_o=v_o * 1e-3,  # the direction of the step is what is blocked
            omega_o=omega_o * 1e-3,
            dt_s=self.dt_s,
            centroid_oct_mm=T_oct_sample[:3, 3],
            pivot_oct_mm=apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0],
            R_oct_base=self.T_oct_base[:3, :3],
            max_speed_mm_s=self.hexapod.limits.max_speed_mm_s,
            max_speed_deg_s=self.hexapod.limits.max_speed_deg_s,
        )
        q = self._target(move)
        assert self._q_start is not None
        if not self.safety.contains(q, self._q_start):
            return (
                "the next step would leave the safety envelope "
                f"({self.safety.describe()}: {self.safety.outside_words(q, self._q_start)}); "
                "the sample is too far from its reference pose for this rig: re-mount it closer "
                "to where the reference was taken, or home the robot and start again"
            )
        beyond = self.hexapod.limits.beyond_words(q)
        return (
            "the next step would leave the hexapod's workspace ("
            + ("; ".join(beyond) or "an axis at its travel limit")
            + "); home the robot, re-mount the sample closer to its reference pose and start again"
        )


#: The verdict of an estimate taken to bring the sample into view: not judged by the gate.
_BRING_IN = GateVerdict(
    accepted=True, innovation_mm=0.0, innovation_deg=0.0, bound_mm=math.inf, bound_deg=math.inf
)
#: A window's cloud cut off by the window's border: not used, taken again on the full pattern.
_RETAKE = dataclasses.replace(_BRING_IN, accepted=False)


def _device_words(exc: DeviceError) -> str:
    """A device error as a job's reason, naming the device it came from."""
    hexapod = isinstance(exc, (HexapodFaultError, HexapodLimitError))
    return f"{'hexapod' if hexapod else 'scanner'}: {exc}"


def _seen_pose(estimate: PoseEstimate) -> FloatArray:
    """The pose a record shows: the estimate's; for one that matched nothing (no pose), the
    cloud's own PCA frame, what the scan saw."""
    if estimate.quality.matched or estimate.T_oct_pca is None:
        return estimate.T_oct_sample
    return estimate.T_oct_pca


def _compute_s(timings: dict[str, float]) -> float:
    """The pose estimate's and the control's seconds in an iteration's ``timings`` (estimate
    stages as ``estimate.total`` or bare ``total``); not the acquisition, which on a simulated
    rig is rendering, not the scanner's time."""
    estimate = timings.get("estimate.total", timings.get("total", 0.0))
    return max(float(estimate), 0.0) + max(float(timings.get("control", 0.0)), 0.0)


def _deg(twist: FloatArray) -> FloatArray:
    """A twist (mm/s, rad/s) with its angular part in deg/s, for records and reports."""
    return np.concatenate([twist[:3], np.rad2deg(twist[3:])])
