"""The 3D visual servoing law (paper, section II-C; SPEC §3), as pure functions.

ViSP's vpServo role: composes the feature of ``features.py`` with gains into a twist, then
takes the twist to the hexapod. Inside: mm, rad, s; degrees where a name says ``_deg``.

- ``sample_twist`` is the form the loop uses: ``v_o = -λt (t - t*)``, ``ω_o = -λr θu``; each
  component of ``e`` decays as ``exp(-λ t)`` at its own rate and the centroid moves on a
  straight line. ``camera_twist`` is the paper's form (``v_c = -L_3D⁻¹ Λ e``) and gives the same
  motion through ``sample_twist_from_camera_twist``.
- **Discrete stability.** Commanding ``twist · Δt`` once per control step ``Δt`` gives, per
  component, ``e_{k+1} = (1 - λΔt) e_k`` (exactly so with ``pivot_motion``'s finite step):
  stable iff ``λΔt < 2``, no overshoot (no sign flip) iff ``λΔt ≤ 1``, dead-beat at
  ``λΔt = 1``. ``default_control_step_s`` picks ``Δt = 1 / max(λt, λr)``: the fastest
  component is dead-beat and the slow one gets the largest step compatible with that (paper's
  λt = 3, λr = 0.52: Δt = 1/3 s; test 10's λt = 0.8, λr = 0.2: Δt = 1.25 s).
- Gains are a plain ``float`` (constant) or an ``AdaptiveGain``, evaluated on the norm of the
  error part they act on: ``|t - t*|`` in mm for λt, ``|θu|`` in rad for λr. For the stability
  rule an adaptive gain counts with its largest value, ``λ0``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray, rotation_from_theta_u
from server.servo.convergence import ConvergenceTracker, ServoStatus
from server.servo.features import L_3d_inv, as_feature_error, camera_feature_error, feature_error

__all__ = [
    "AdaptiveGain",
    "ConvergenceTracker",  # re-exported from convergence.py
    "Gain",
    "ServoStatus",
    "camera_twist",
    "camera_twist_from_sample_twist",
    "check_control_step",
    "default_control_step_s",
    "feature_error",  # re-exported from features.py for the loop
    "gain_value",
    "limited_pivot_motion",
    "max_gain",
    "pivot_motion",
    "sample_twist",
    "sample_twist_from_camera_twist",
    "saturate",
]


@dataclasses.dataclass(frozen=True)
class AdaptiveGain:
    """ViSP's vpAdaptiveGain: ``λ(x) = (λ0 - λ∞) exp(-λ'0 x / (λ0 - λ∞)) + λ∞``; high near the
    goal (fast final convergence), low far from it (moderate speed at the start)."""

    lambda_0: float
    """Gain at x = 0 (1/s)."""
    lambda_inf: float
    """Gain as x → ∞ (1/s)."""
    lambda_dot_0: float
    """Slope magnitude at x = 0: λ'(0) = -λ'0 (1/(s · unit of x))."""

    def __post_init__(self) -> None:
        if not self.lambda_0 >= self.lambda_inf > 0.0:
            raise ValueError(
                f"an adaptive gain needs λ0 >= λ∞ > 0, got λ0={self.lambda_0}, λ∞={self.lambda_inf}"
            )
        if not self.lambda_dot_0 > 0.0:
            raise ValueError(f"an adaptive gain needs λ'0 > 0, got {self.lambda_dot_0}")

    def __call__(self, x: float) -> float:
        span = self.lambda_0 - self.lambda_inf
        if span == 0.0:  # λ0 = λ∞: a constant gain
            return self.lambda_inf
        return span * math.exp(-self.lambda_dot_0 * float(x) / span) + self.lambda_inf


Gain = float | AdaptiveGain


def gain_value(gain: Gain, x: float) -> float:
    """The value of a constant or adaptive gain for an error of norm ``x``."""
    if isinstance(gain, AdaptiveGain):
        return gain(x)
    if not float(gain) > 0.0:
        raise ValueError(f"a gain must be > 0, got {gain}")
    return float(gain)


def max_gain(gain: Gain) -> float:
    """The largest value a gain takes (λ0 for an adaptive one): what the stability rule sees."""
    return gain.lambda_0 if isinstance(gain, AdaptiveGain) else gain_value(gain, 0.0)


def _gains(e: FloatArray, lambda_t: Gain, lambda_r: Gain) -> tuple[float, float]:
    return (
        gain_value(lambda_t, float(np.linalg.norm(e[:3]))),
        gain_value(lambda_r, float(np.linalg.norm(e[3:]))),
    )


def sample_twist(
    e: npt.ArrayLike, *, lambda_t: Gain, lambda_r: Gain
) -> tuple[FloatArray, FloatArray]:
    """Sample twist ``(v_o mm/s, ω_o rad/s)`` in the ``oct`` frame, ``v_o`` at the centroid."""
    e = as_feature_error(e)
    lt, lr = _gains(e, lambda_t, lambda_r)
    # L_θu⁻¹ θu = θu, so -λr L_θu⁻¹ θu needs no matrix.
    return -lt * e[:3], -lr * e[3:]  # eqs. 12-13


def camera_twist(
    e: npt.ArrayLike, t_mm: npt.ArrayLike, *, lambda_t: Gain, lambda_r: Gain
) -> FloatArray:
    """The paper's law ``v_c = -L_3D⁻¹ Λ e_c`` (equivalent scanner twist ``(v, ω)`` in the
    ``oct`` frame) for our error ``e`` and the centroid ``t_mm``.

    Λ acts first: ``-Λ L_3D⁻¹ e_c`` would couple rotation into translation when λt ≠ λr and
    bend the centroid's path."""
    e = as_feature_error(e)
    lt, lr = _gains(e, lambda_t, lambda_r)
    Lambda = np.repeat([lt, lr], 3)
    return -L_3d_inv(t_mm, e[3:]) @ (Lambda * camera_feature_error(e))  # eq. 12


def sample_twist_from_camera_twist(
    v_c: npt.ArrayLike, t_mm: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The sample twist ``(v_o, ω_o)`` equivalent to the scanner twist ``v_c = (v, ω)``:
    ``ω_o = -ω``, ``v_o = -v - ω x t``."""
    v_c = as_feature_error(v_c)
    v, w = v_c[:3], v_c[3:]
    return -v - np.cross(w, np.asarray(t_mm, dtype=np.float64)), -w


def camera_twist_from_sample_twist(
    v_o: npt.ArrayLike, omega_o: npt.ArrayLike, t_mm: npt.ArrayLike
) -> FloatArray:
    """The inverse map: the scanner twist ``v_c = (v, ω)`` with ``ω = -ω_o``,
    ``v = -v_o - ω x t`` (what a trace records as ``v_c``)."""
    omega = -np.asarray(omega_o, dtype=np.float64)
    v = -np.asarray(v_o, dtype=np.float64) - np.cross(omega, np.asarray(t_mm, dtype=np.float64))
    return np.concatenate([v, omega])


def pivot_motion(
    *,
    v_o: npt.ArrayLike,
    omega_o: npt.ArrayLike,
    dt_s: float,
    centroid_oct_mm: npt.ArrayLike,
    pivot_oct_mm: npt.ArrayLike,
    R_oct_base: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """One control step of the sample twist as a hexapod relative move: the pivot's
    displacement and the θu rotation about the pivot, both in the ``base`` frame
    (``Hexapod.move_relative``'s convention: ``x ↦ R_Δ (x - p) + p + Δp``).

    The step is exact, not first-order: the centroid moves by exactly ``v_o Δt`` and the
    body turns by ``exp(ω_o Δt)`` about it, which keeps the centroid on its straight line
    however large the rotation step. ``R_oct_base`` is the controller's hand-eye estimate, and
    ``pivot_oct_mm`` the pivot's current position mapped to ``oct`` through that estimate."""
    c = np.asarray(centroid_oct_mm, dtype=np.float64)
    p = np.asarray(pivot_oct_mm, dtype=np.float64)
    step_rad = np.asarray(omega_o, dtype=np.float64) * dt_s
    R_delta = rotation_from_theta_u(step_rad)
    # Same rigid map about c and about p: c + vΔt + R_Δ(x - c) = p + Δp + R_Δ(x - p).
    dp_oct = c + np.asarray(v_o, dtype=np.float64) * dt_s + R_delta @ (p - c) - p
    R_base_oct = np.asarray(R_oct_base, dtype=np.float64).T
    return R_base_oct @ dp_oct, np.rad2deg(R_base_oct @ step_rad)


def saturate(
    translation_mm: npt.ArrayLike,
    rotation_deg: npt.ArrayLike,
    *,
    dt_s: float,
    max_speed_mm_s: float,
    max_speed_deg_s: float,
) -> tuple[FloatArray, FloatArray, float]:
    """Scale the whole 6-D step by one factor ≤ 1 so that ``|translation| / Δt`` and
    ``|rotation| / Δt`` stay within the speed limits (norms, as ``HexapodLimits`` states
    them); the direction is kept. Returns ``(translation_mm, rotation_deg, scale)``."""
    if not (dt_s > 0.0 and max_speed_mm_s > 0.0 and max_speed_deg_s > 0.0):
        raise ValueError("saturate needs dt_s, max_speed_mm_s and max_speed_deg_s > 0")
    dt_mm = np.asarray(translation_mm, dtype=np.float64)
    dr_deg = np.asarray(rotation_deg, dtype=np.float64)
    scale = 1.0
    for norm, limit in (
        (float(np.linalg.norm(dt_mm)), max_speed_mm_s * dt_s),
        (float(np.linalg.norm(dr_deg)), max_speed_deg_s * dt_s),
    ):
        if norm > limit:
            scale = min(scale, limit / norm)
    return dt_mm * scale, dr_deg * scale, scale


def limited_pivot_motion(
    *,
    v_o: npt.ArrayLike,
    omega_o: npt.ArrayLike,
    dt_s: float,
    centroid_oct_mm: npt.ArrayLike,
    pivot_oct_mm: npt.ArrayLike,
    R_oct_base: npt.ArrayLike,
    max_speed_mm_s: float,
    max_speed_deg_s: float,
) -> tuple[FloatArray, FloatArray, float]:
    """``pivot_motion`` then ``saturate``, keeping the centroid on its straight line.

    Scaling the pivot step is not exact (its rotation-induced part is not linear in the
    angle), but scaling the twist is: the step is recomputed with the twist scaled, and the
    final ``saturate`` only trims what is left (a second-order amount). Returns
    ``(translation_base_mm, rotation_base_deg, scale)``, ``scale`` the twist's factor."""
    v = np.asarray(v_o, dtype=np.float64)
    w = np.asarray(omega_o, dtype=np.float64)
    limits = {"dt_s": dt_s, "max_speed_mm_s": max_speed_mm_s, "max_speed_deg_s": max_speed_deg_s}
    scale = 1.0
    for _ in range(3):  # fixed point: each pass is already close (near-linear in the scale)
        move = pivot_motion(
            v_o=v * scale,
            omega_o=w * scale,
            dt_s=dt_s,
            centroid_oct_mm=centroid_oct_mm,
            pivot_oct_mm=pivot_oct_mm,
            R_oct_base=R_oct_base,
        )
        translation, rotation, s = saturate(*move, **limits)
        if s == 1.0:
            break
        scale *= s
    return translation, rotation, scale


def default_control_step_s(lambda_t: Gain, lambda_r: Gain) -> float:
    """``Δt = 1 / max(λt, λr)``: the faster component dead-beat, the slower without overshoot."""
    return 1.0 / max(max_gain(lambda_t), max_gain(lambda_r))


class UnstableStepError(ValueError):
    """A gain and control step beyond the stability bound (``check_control_step``), with the
    request's words for what to change."""

    def __init__(self, message: str, *, gain: str, most_s: float, dead_beat_s: float) -> None:
        super().__init__(message)
        self.gain = gain
        """The gain's request field: ``lambda_t`` or ``lambda_r``."""
        self.most_s = most_s
        """The control step (s) at which this gain reaches the bound: use one below it."""
        self.dead_beat_s = dead_beat_s
        """The control step (s) of a dead-beat step for this gain (λΔt = 1)."""


def check_control_step(
    lambda_t: Gain, lambda_r: Gain, dt_s: float, *, max_gain_step: float = 2.0
) -> None:
    """Raise ValueError, in words, when the discrete loop would not be stable enough:
    ``λΔt`` at or above ``max_gain_step`` for a gain (2: the bare stability bound of a
    perfectly calibrated rig; ``SafetyEnvelope.max_gain_step`` adds the margin for the rig's
    calibration error)."""
    if not dt_s > 0.0:
        raise ValueError(f"the control step must be > 0 s, got {dt_s}")
    for name, gain in (("lambda_t", lambda_t), ("lambda_r", lambda_r)):
        product = max_gain(gain) * dt_s
        if product >= max_gain_step:
            why = (
                "each step multiplies the error by 1 - λΔt"
                if max_gain_step >= 2.0
                else "the most this rig allows for its hand-eye calibration error; beyond it "
                "the loop oscillates or runs away"
            )
            raise UnstableStepError(
                f"unstable control step: {name} · control_step_s = {max_gain(gain):g} x "
                f"{dt_s:g} s = {product:g} >= {max_gain_step:.3g} ({why}); use "
                f"control_step_s <= {1.0 / max_gain(gain):g} s for no overshoot",
                gain=name,
                most_s=max_gain_step / max_gain(gain),
                dead_beat_s=1.0 / max_gain(gain),
            )
