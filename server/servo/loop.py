"""The closed loop: acquire → estimate → control → move, headless and stoppable.

One object, `ServoLoop`, used by the CLI demo and by the server's background task. It talks
only to the device ports (`OctScanner`, `Hexapod`) and to the controller's own hand-eye
estimate ``T_oct_base``: it never knows whether the devices are simulated.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import DeviceError, Hexapod, HexapodLimitError, OctScanner, Volume
from server.servo.estimator import PoseEstimate, PoseEstimator
from server.servo.geometry import FloatArray, apply_T, pose_error, theta_u
from server.servo.law import (
    ConvergenceTracker,
    Gain,
    camera_twist_from_sample_twist,
    check_control_step,
    default_control_step_s,
    feature_error,
    limited_pivot_motion,
    sample_twist,
)

JobState = Literal["queued", "running", "converged", "failed", "stopped", "interrupted"]
Method = Literal["pca", "pca+icp"]


@dataclasses.dataclass(frozen=True)
class ServoParams:
    """Parameters of one repositioning run. Defaults are the paper's (TABLE II)."""

    method: Method = "pca+icp"
    """``"pca"`` is the paper's method; ``"pca+icp"`` refines it by ICP on the reference."""
    lambda_t: Gain = 3.0
    """Translation gain λt (1/s)."""
    lambda_r: Gain = 0.52
    """Rotation gain λr (1/s)."""
    control_step_s: float | None = None
    """Δt of the discrete law; None: 1/max(λt, λr) (the fastest component dead-beat)."""
    tol_t_mm: float | None = None
    """Converged when |t − t*| stays under this (None: 2 µm for pca+icp, 10 µm for pca) …"""
    tol_r_deg: float | None = None
    """… and |θu| under this (None: 0.02° for pca+icp, 0.1° for pca; both below the methods'
    accuracy goals, and the pca ones above its estimate's noise) …"""
    k_converged: int = 5
    """… for this many consecutive iterations …"""
    convergence: Literal["each", "mean"] = "mean"
    """… each of them, or their mean (robust to estimate noise above the tolerance)."""
    k_diverging: int = 5
    """Failed when the error grew this many iterations in a row."""
    max_iterations: int = 100
    """Failed when not converged after this many iterations."""
    min_points: int = 50
    """Failed when the segmented cloud has fewer points (sample lost) …"""
    min_point_fraction: float = 0.25
    """… or fewer than this fraction of the reference's points."""
    max_jump_deg: float = 30.0
    """Failed when the estimate turns by more than the last step's rotation plus this (a frame
    flip, or a different sample): a fault stops the loop rather than guessing."""
    max_jump_mm: float = 0.5
    """Likewise for the centroid's displacement beyond the last step's."""
    acquire_followup: bool = True
    """After convergence, acquire the follow-up C-scan at the reached pose."""

    def tolerances(self) -> tuple[float, float]:
        """(tol_t_mm, tol_r_deg) in force."""
        t_default, r_default = (0.002, 0.02) if self.method == "pca+icp" else (0.01, 0.1)
        return (
            t_default if self.tol_t_mm is None else self.tol_t_mm,
            r_default if self.tol_r_deg is None else self.tol_r_deg,
        )

    def dt_s(self) -> float:
        """The control step in use; refuses one that makes the discrete loop unstable."""
        lt, lr = self.lambda_t, self.lambda_r
        dt = default_control_step_s(lt, lr) if self.control_step_s is None else self.control_step_s
        check_control_step(lt, lr, dt)
        return dt


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """What one iteration saw and did (the job's trace)."""

    iteration: int
    time_s: float
    """Seconds since the loop started."""
    T_oct_sample: FloatArray
    """Estimated sample pose (4x4, mm)."""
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
    touches_fov_border: bool
    timings_s: dict[str, float]
    """Stage timings: acquire, the estimator's stages, control, move."""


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
        params: ServoParams = ServoParams(),
    ) -> None:
        self.scanner = scanner
        self.hexapod = hexapod
        self.T_oct_base = np.asarray(T_oct_base_estimate, dtype=np.float64)
        self.reference = reference
        self.params = params
        self.dt_s = params.dt_s()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._emergency = False
        self._subscribers: list[Callable[[IterationRecord], None]] = []
        self.state: JobState = "queued"

    def subscribe(self, callback: Callable[[IterationRecord], None]) -> None:
        """Call ``callback(record)`` after every iteration (from the loop's thread)."""
        self._subscribers.append(callback)

    def stop(self, reason: str = "stopped by operator", *, emergency: bool = False) -> None:
        """Ask the loop to end. The robot halts now (a move in progress is cut short); after
        an emergency stop the hexapod stays faulted until an operator clears it."""
        self._stop_reason = reason
        self._emergency = self._emergency or emergency
        self._stop.set()
        self.hexapod.stop()

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> ServoResult:
        p = self.params
        t0 = time.perf_counter()
        self.state = "running"
        tol_t_mm, tol_r_deg = p.tolerances()
        tracker = ConvergenceTracker(
            tol_t_mm=tol_t_mm,
            tol_r_deg=tol_r_deg,
            k=p.k_converged,
            k_grow=p.k_diverging,
            criterion=p.convergence,
        )
        min_points = p.min_points
        if self.reference.n_points is not None:
            min_points = max(min_points, int(p.min_point_fraction * self.reference.n_points))
        expected_move: tuple[float, float] = (0.0, 0.0)  # centroid mm, rotation deg
        records: list[IterationRecord] = []
        previous: FloatArray | None = None
        estimate: PoseEstimate | None = None
        last_error: FloatArray | None = None

        def end(state: JobState, reason: str) -> ServoResult:
            self.state = state
            if state == "stopped" and not self._emergency:
                # An orderly stop: the move was cut short, the robot may move again. (Cleared
                # here, in the loop's thread, so that it cannot race the halting move.)
                self.hexapod.clear_fault()
            followup_volume = followup_estimate = None
            if state == "converged" and p.acquire_followup:
                try:
                    followup_volume, followup_estimate = self._acquire_and_estimate(previous)
                except DeviceError as exc:
                    state, reason = "failed", f"follow-up acquisition failed: {exc}"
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
            )

        for iteration in range(p.max_iterations):
            if self._stop.is_set():
                return end("stopped", self._stop_reason)
            timings: dict[str, float] = {}
            q_before = np.asarray(self.hexapod.q(), dtype=np.float64)
            try:
                t_acq = time.perf_counter()
                volume = self.scanner.acquire()
                timings["acquire"] = time.perf_counter() - t_acq
                estimate = self._estimate(volume, previous)
            except DeviceError as exc:
                return end("failed", f"scanner: {exc}")
            timings.update({f"estimate.{k}": v for k, v in estimate.timings_s.items()})
            q = estimate.quality
            if q.n_points < min_points:
                return end("failed", f"too few points: {q.n_points} < {min_points} (sample lost?)")
            if q.touches_fov_border:
                return end("failed", "the sample touches the field of view's border")
            if previous is not None:
                jump = _jump(previous, estimate.T_oct_sample)
                if jump[1] > expected_move[1] + p.max_jump_deg or (
                    jump[0] > expected_move[0] + p.max_jump_mm
                ):
                    return end(
                        "failed",
                        f"the pose estimate jumped by {jump[0]:.3f} mm and {jump[1]:.1f}° in one"
                        f" step (commanded {expected_move[0]:.3f} mm, {expected_move[1]:.1f}°):"
                        " a frame flip or a changed sample; not guessing",
                    )

            t_ctl = time.perf_counter()
            e = feature_error(estimate.T_oct_sample, self.reference.T_oct_sample)
            last_error = pose_error(self.reference.T_oct_sample, estimate.T_oct_sample)
            status = tracker.update(e)
            v_o, omega_o = sample_twist(e, lambda_t=p.lambda_t, lambda_r=p.lambda_r)
            done = status != "running" or self._stop.is_set()
            move_t, move_r, scale = np.zeros(3), np.zeros(3), 0.0
            if not done:
                move_t, move_r, scale = self._step(estimate.T_oct_sample, v_o, omega_o)
                expected_move = (
                    scale * float(np.linalg.norm(v_o)) * self.dt_s,
                    float(np.linalg.norm(move_r)),
                )
            timings["control"] = time.perf_counter() - t_ctl

            t_move = time.perf_counter()
            fault: str | None = None
            if not done and scale > 0.0:
                try:
                    self.hexapod.move_relative(translation_mm=move_t, rotation_deg=move_r)
                except HexapodLimitError as exc:
                    fault = f"hexapod limit: {exc}"
                except DeviceError as exc:
                    fault = f"hexapod: {exc}"
            timings["move"] = time.perf_counter() - t_move
            previous = estimate.T_oct_sample
            record = IterationRecord(
                iteration=iteration,
                time_s=time.perf_counter() - t0,
                T_oct_sample=estimate.T_oct_sample,
                error=last_error,
                v_c=_deg(
                    camera_twist_from_sample_twist(v_o, omega_o, estimate.T_oct_sample[:3, 3])
                ),
                sample_twist=_deg(np.concatenate([v_o, omega_o])),
                move_translation_mm=move_t,
                move_rotation_deg=move_r,
                step_scale=scale,
                robot_q=q_before,
                n_points=q.n_points,
                touches_fov_border=q.touches_fov_border,
                timings_s=timings,
            )
            records.append(record)
            for callback in self._subscribers:
                callback(record)
            if self._stop.is_set():
                return end("stopped", self._stop_reason)
            if fault is not None:
                return end("failed", fault)
            if status == "converged":
                return end("converged", f"within tolerance for {p.k_converged} iterations")
            if status == "diverging":
                return end("failed", f"error grew for {p.k_diverging} iterations")
            if scale == 0.0:
                return end("failed", "the next step would leave the hexapod's workspace")
        return end("failed", f"not converged after {p.max_iterations} iterations")

    # -- pieces -----------------------------------------------------------------------------
    def _estimate(self, volume: Volume, previous: FloatArray | None) -> PoseEstimate:
        hint = platform_plane_hint(self.T_oct_base, self.hexapod.T_base_platform())
        return self.reference.estimator.estimate(
            volume, platform_plane_hint=hint, previous_T_oct_sample=previous
        )

    def _acquire_and_estimate(self, previous: FloatArray | None) -> tuple[Volume, PoseEstimate]:
        volume = self.scanner.acquire()
        return volume, self._estimate(volume, previous)

    def _step(
        self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """One control step for the robot: to the base frame about the pivot, saturated to the
        velocity limits, then shortened until the target is inside the workspace. Both scale
        the twist, not the pivot step, so the centroid stays on its straight line."""
        pivot_oct = apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0]
        limits = self.hexapod.limits

        def step(f: float) -> tuple[FloatArray, FloatArray, float]:
            return limited_pivot_motion(
                v_o=f * v_o,
                omega_o=f * omega_o,
                dt_s=self.dt_s,
                centroid_oct_mm=T_oct_sample[:3, 3],
                pivot_oct_mm=pivot_oct,
                R_oct_base=self.T_oct_base[:3, :3],
                max_speed_mm_s=limits.max_speed_mm_s,
                max_speed_deg_s=limits.max_speed_deg_s,
            )

        def inside(move: tuple[FloatArray, FloatArray, float]) -> bool:
            q = self.hexapod.q_after_relative(translation_mm=move[0], rotation_deg=move[1])
            return limits.contains(q)

        move = step(1.0)
        if inside(move):
            return move
        lo, hi = 0.0, move[2]  # bisection on the twist's factor: the largest step inside
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(step(mid)) else (lo, mid)
        if lo < 1e-3:
            return np.zeros(3), np.zeros(3), 0.0
        return step(lo)


def _deg(twist: FloatArray) -> FloatArray:
    """A twist (mm/s, rad/s) with its angular part in deg/s, for records and reports."""
    return np.concatenate([twist[:3], np.rad2deg(twist[3:])])


def _jump(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    """Centroid displacement (mm) and rotation angle (deg) between two sample poses."""
    angle = np.linalg.norm(theta_u(T_b[:3, :3] @ T_a[:3, :3].T))
    return float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3])), float(np.rad2deg(angle))
