"""The parameters of one repositioning run (what a request may set), defaults the paper's.

What a request may *not* set — the robot's envelope, its largest step, the calibration bound
behind the stability margin — is the rig's (``safety.SafetyEnvelope``). What the request
leaves open against the rig (the tolerances in force, the control step and its stability
check) is worked out once, by ``ServoParams.resolve``: the job stores, and the loop runs,
what it returns (``ResolvedParams``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from server.core.vocabulary import JobState
from server.estimation.estimator import Method
from server.estimation.verify import VerifyParams
from server.servo.law import (
    AdaptiveGain,
    Gain,
    check_control_step,
    default_control_step_s,
)
from server.servo.safety import SafetyEnvelope
from server.servo.strategy import FastParams, Strategy

__all__ = ["PROMISED", "JobState", "Method", "ResolvedParams", "ServoParams"]

#: What each method promises (tol_t_mm, tol_r_deg): its default tolerances with the ``fast``
#: strategy, which judges single scans. A bound a tolerance tighter than this cannot reach is
#: judged against this (``settle.unsettled``): what the method can measure, not a failure.
PROMISED: dict[Method, tuple[float, float]] = {"pca+icp": (0.005, 0.05), "pca": (0.02, 0.3)}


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
    """Converged when |t − t*| stays under this (None: 2 µm for pca+icp — 5 µm with the fast
    strategy — and 20 µm for pca) …"""
    tol_r_deg: float | None = None
    """… and |θu| under this (None: 0.02° for pca+icp — 0.05° fast —, 0.3° for pca). A
    verdict is only as good as the estimate behind it: a tolerance below the estimate's noise
    can never be earned on error norms. The pca defaults sit under the paper's goal (≈ 50 µm)
    and its reported accuracy (0.41°) and above its measured noise floor (rotation norm
    0.16–0.29° at the half preset); the pca+icp ones far below both …"""
    k_converged: int = 5
    """… for this many consecutive iterations …"""
    convergence: Literal["each", "mean"] = "mean"
    """… each of their norms, or their mean norm and the last one (see convergence.py)."""
    k_diverging: int = 5
    """Failed when the error grew this many iterations in a row."""
    max_iterations: int = 100
    """Failed when not converged after this many iterations."""
    min_points: int = 50
    """Failed when the segmented cloud has fewer points (sample lost) …"""
    min_point_fraction: float = 0.25
    """… or fewer than this fraction of the reference's points."""
    max_jump_deg: float = 30.0
    """Failed at once when the estimate turns by more than this beyond its prediction (a
    frame flip, or a different sample): a fault stops the loop rather than guessing."""
    max_jump_mm: float = 0.5
    """Likewise for the centroid's displacement beyond its prediction."""
    max_rejections: int = 3
    """Estimates in a row beyond what the last step and the measured noise explain (each is
    rejected and the volume taken again) after which they are judged among themselves:
    re-anchored on when they agree, failed when they do not."""
    acquire_followup: bool = True
    """After convergence, acquire the follow-up C-scan at the reached pose."""
    site_id: int | None = None
    """A marked site of the reference (issue 23) the registration is weighted to; the site
    itself reaches the estimator with the reference (``session.build_reference``)."""
    strategy: Strategy = "paper"
    """``"paper"``: the paper's law, gains and a scan of the reference's grid every iteration;
    ``"fast"``: coarse scans while far, dead-beat steps while the estimate is trusted and a
    verdict from scans on the reference's grid only (``server.servo.strategy``)."""
    fast: FastParams = dataclasses.field(default_factory=FastParams)
    """The ``fast`` strategy's settings."""
    verify: VerifyParams = dataclasses.field(default_factory=VerifyParams)
    """What a scan near the goal must match of its reference to be used (``verify``): a
    verdict comes only from scans that match, for both methods and strategies."""

    def tolerances(self) -> tuple[float, float]:
        """(tol_t_mm, tol_r_deg) in force. ``fast`` with ``pca+icp`` judges single scans, not
        a mean of five: its default is the accuracy it promises (5 µm, 0.05°), which the
        reference pattern's estimate noise (≈ 0.5 µm, 0.01° per axis at rig realism, full
        preset) earns with two scans in a row."""
        if self.method == "pca+icp":
            t_default, r_default = (
                PROMISED[self.method] if self.strategy == "fast" else (0.002, 0.02)
            )
        else:
            t_default, r_default = PROMISED[self.method]
        return (
            t_default if self.tol_t_mm is None else self.tol_t_mm,
            r_default if self.tol_r_deg is None else self.tol_r_deg,
        )

    def dt_s(self, safety: SafetyEnvelope | None = None) -> float:
        """The control step in use; refuses (ValueError, in words) one that makes the discrete
        loop unstable, with the margin of ``safety``'s calibration bound when given."""
        lt, lr = self.lambda_t, self.lambda_r
        dt = default_control_step_s(lt, lr) if self.control_step_s is None else self.control_step_s
        bound = 2.0 if safety is None else safety.max_gain_step
        check_control_step(lt, lr, dt, max_gain_step=bound)
        return dt

    def resolve(self, safety: SafetyEnvelope | None = None) -> ResolvedParams:
        """These parameters against a rig's envelope (``safety``; None: a perfectly calibrated
        rig's bare stability bound): the control step checked (ValueError, in words, for one
        that makes the discrete loop unstable) and the tolerances in force filled in."""
        dt_s = self.dt_s(safety)
        tol_t_mm, tol_r_deg = self.tolerances()
        filled = dataclasses.replace(self, tol_t_mm=tol_t_mm, tol_r_deg=tol_r_deg)
        return ResolvedParams(params=filled, dt_s=dt_s)

    def contraction(self, dt_s: float) -> tuple[float, float]:
        """The slowest per-step error factor ``|1 - λΔt|`` each gain promises (translation,
        rotation): what the stall test expects."""

        def worst(gain: Gain) -> float:
            values = (gain.lambda_0, gain.lambda_inf) if isinstance(gain, AdaptiveGain) else (gain,)
            return max(abs(1.0 - float(v) * dt_s) for v in values)

        return worst(self.lambda_t), worst(self.lambda_r)


@dataclasses.dataclass(frozen=True)
class ResolvedParams:
    """A run's parameters resolved against its rig (``ServoParams.resolve``), once: what the
    job stores and what its loop runs with."""

    params: ServoParams
    """The request's, with the tolerances in force filled in (stored as in force, not as
    "default"); ``control_step_s`` stays as asked (None: the default below)."""
    dt_s: float
    """The control step in use, checked against the rig's stability bound."""
