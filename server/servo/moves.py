"""The robot's step for a sample twist, within the hexapod's workspace and the rig's safety
envelope (the servo loop's ``command``), and why none is left when none is."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.devices.interfaces import Hexapod
from server.estimation.estimator import PoseEstimate
from server.geometry.transforms import FloatArray, apply_T, rotation_from_theta_u
from server.servo.law import Gain, limited_pivot_motion
from server.servo.safety import SafetyEnvelope

__all__ = ["Blocked", "Move", "MoveLimiter", "moved_cloud", "step_shares", "whole_step"]

#: A robot step: pivot translation (mm, base), rotation about the pivot (θu deg, base), and
#: the factor (≤ 1) the twist was scaled by to fit the limits.
Move = tuple[FloatArray, FloatArray, float]


@dataclasses.dataclass(frozen=True)
class Blocked:
    """A correction beyond the robot's limits."""

    words: str
    """The limits it would cross, in words."""
    from_home: bool
    """The same motion fits the travel from the home pose (and the envelope): homing the
    robot, not a hand, is the remedy."""


@dataclasses.dataclass(frozen=True)
class MoveLimiter:
    """The robot's step for a sample twist: to the base frame about the pivot, saturated to
    the velocity limits and to the rig's largest step (per step, whatever Δt), then shortened
    until the target is inside both the workspace and the safety envelope around the start
    pose. All of it scales the twist, not the pivot step, so the centroid stays on its
    straight line."""

    hexapod: Hexapod
    safety: SafetyEnvelope
    T_oct_base: FloatArray
    """The controller's hand-eye estimate."""
    dt_s: float
    """The control step."""
    q_start: FloatArray
    """The hexapod's axes when the run began: the safety envelope is around them."""
    paced: bool = True
    """The step is the twist applied for Δt, at most at the hexapod's top speed (the paper's
    law at its fixed period). False (the ``fast`` strategy): a move takes its own travel
    time at top speed, so only the rig's largest step bounds it (at Δt = 1/3 s the speed
    bound cut a rotation to 3.3° a step, two more scans and moves for the flies' 22°)."""

    def step(self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray) -> Move:
        """The largest step along the twist inside the limits (zero: none is)."""
        pivot_oct = apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0]

        def step(f: float) -> Move:
            return self._saturated(T_oct_sample, f * v_o, f * omega_o, pivot_oct_mm=pivot_oct, f=f)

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

    def crossed_words(
        self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray
    ) -> str | None:
        """The limits the step along the twist crosses before ``step`` shortens it to fit
        them (the workspace, the safety envelope), in words; None: it fits them (a step
        shortened, if at all, only by the speed or the rig's largest step)."""
        pivot_oct = apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0]
        move = self._saturated(T_oct_sample, v_o, omega_o, pivot_oct_mm=pivot_oct)
        return None if self._allowed(move) else self._limit_words(self._target(move), remedy=False)

    def _saturated(
        self,
        T_oct_sample: FloatArray,
        v_o: FloatArray,
        omega_o: FloatArray,
        *,
        pivot_oct_mm: FloatArray,
        f: float = 1.0,
    ) -> Move:
        """The twist's step saturated to the speed and the rig's largest step (not yet to
        the workspace or the envelope); its factor times ``f``, the twist's own."""
        limits, safety = self.hexapod.limits, self.safety
        speed_mm_s = limits.max_speed_mm_s if self.paced else np.inf
        speed_deg_s = limits.max_speed_deg_s if self.paced else np.inf
        t, r, s = limited_pivot_motion(
            v_o=v_o,
            omega_o=omega_o,
            dt_s=self.dt_s,
            centroid_oct_mm=T_oct_sample[:3, 3],
            pivot_oct_mm=pivot_oct_mm,
            R_oct_base=self.T_oct_base[:3, :3],
            max_speed_mm_s=min(speed_mm_s, safety.max_step_mm / self.dt_s),
            max_speed_deg_s=min(speed_deg_s, safety.max_step_deg / self.dt_s),
        )
        return t, r, f * s  # the twist's whole factor

    def blocked_words(
        self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray, *, remedy: bool = True
    ) -> str:
        """Why no step could be taken (and, with ``remedy``, what to do), in words."""
        move = self._unsaturated(T_oct_sample, v_o * 1e-3, omega_o * 1e-3)  # its direction
        return self._limit_words(self._target(move), remedy=remedy)

    def correction_blocked(
        self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray
    ) -> Blocked | None:
        """Whether the whole correction (the twist ``(v_o, ω_o)`` for one control step: the
        error over Δt) ends beyond the workspace or the safety envelope, or None. Only its
        end is judged: the loop's own path there depends on its gains, and a correction that
        ends inside is left to the steps' own limits."""
        q = self._target(self._unsaturated(T_oct_sample, v_o, omega_o))
        if self.hexapod.limits.contains(q) and self.safety.contains(q, self.q_start):
            return None
        # The same motion from the home pose: inside the travel, homing is the remedy (the
        # robot stands near a limit); beyond it or the envelope, a hand must re-place it.
        offset = q - np.asarray(self.hexapod.q(), dtype=np.float64)
        from_home = self.safety.contains(q, self.q_start) and self.hexapod.limits.contains(offset)
        return Blocked(words=self._limit_words(q, remedy=False), from_home=from_home)

    def _unsaturated(self, T_oct_sample: FloatArray, v_o: FloatArray, omega_o: FloatArray) -> Move:
        return limited_pivot_motion(
            v_o=v_o,
            omega_o=omega_o,
            dt_s=self.dt_s,
            centroid_oct_mm=T_oct_sample[:3, 3],
            pivot_oct_mm=apply_T(self.T_oct_base, self.hexapod.pivot_in_base_mm()[None])[0],
            R_oct_base=self.T_oct_base[:3, :3],
            max_speed_mm_s=np.inf,
            max_speed_deg_s=np.inf,
        )

    def _limit_words(self, q: FloatArray, *, remedy: bool = True) -> str:
        """The limits ``q`` is beyond, in words (and, with ``remedy``, what to do)."""
        crossed: list[str] = []
        if not self.safety.contains(q, self.q_start):
            crossed.append(
                f"the safety envelope ({self.safety.describe()}: "
                f"{self.safety.outside_words(q, self.q_start)})"
            )
        if not self.hexapod.limits.contains(q):
            beyond = "; ".join(self.hexapod.limits.beyond_words(q)) or "an axis at its travel limit"
            crossed.append(f"the hexapod's workspace ({beyond})")
        words = " and ".join(crossed) or "the robot's limits"
        if not remedy:
            return words
        todo = (
            "the sample is too far from its reference pose for this rig: re-mount it closer "
            "to where the reference was taken, or home the robot and start again"
            if not self.safety.contains(q, self.q_start)
            else "home the robot, re-mount the sample closer to its reference pose and start again"
        )
        return f"the next step would leave {words}; {todo}"

    def _target(self, move: Move) -> FloatArray:
        return self.hexapod.q_after_relative(translation_mm=move[0], rotation_deg=move[1])

    def _allowed(self, move: Move) -> bool:
        q = self._target(move)
        return self.hexapod.limits.contains(q) and self.safety.contains(q, self.q_start)


def whole_step(lambda_t: Gain, lambda_r: Gain, move: Move, *, dt_s: float) -> bool:
    """Whether a step is dead-beat on both components (λΔt = 1) and not shortened."""
    dead_beat = all(
        isinstance(g, float) and abs(g * dt_s - 1.0) < 1e-9 for g in (lambda_t, lambda_r)
    )
    return dead_beat and move[2] >= 1.0


def step_shares(
    lambda_t: Gain, lambda_r: Gain, move: Move, *, dt_s: float
) -> tuple[float, float] | None:
    """The share of the error a step corrects (translation, rotation): λΔt times its
    saturation factor; None for a gain that is no constant (an adaptive one)."""
    if not (isinstance(lambda_t, float) and isinstance(lambda_r, float)):
        return None
    return lambda_t * dt_s * move[2], lambda_r * dt_s * move[2]


def moved_cloud(
    estimate: PoseEstimate, move: Move, v_o: FloatArray, omega_o: FloatArray, *, dt_s: float
) -> FloatArray:
    """Where the step takes the estimate's cloud (oct frame): turned about the centroid and
    displaced with it by the twist's share ``move[2]`` over Δt (the gate's prediction)."""
    P = np.asarray(estimate.points_mm, dtype=np.float64)
    c = estimate.T_oct_sample[:3, 3]
    R = rotation_from_theta_u(move[2] * omega_o * dt_s)
    return (P - c) @ R.T + c + move[2] * v_o * dt_s
