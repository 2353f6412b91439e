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
from typing import Literal

import numpy as np
import numpy.typing as npt

from server.servo.features import L_3d_inv, as_feature_error, camera_feature_error, feature_error
from server.servo.geometry import FloatArray, rotation_from_theta_u

__all__ = [
    "AdaptiveGain",
    "ConvergenceTracker",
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

ServoStatus = Literal["running", "converged", "diverging"]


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


@dataclasses.dataclass
class ConvergenceTracker:
    """Stop criteria on the error sequence: converged when ``|t - t*|`` and ``|θu|`` stay
    under their tolerances for ``k`` consecutive updates — each of them (``criterion="each"``)
    or their mean (``"mean"``: for estimates whose noise exceeds the tolerance, e.g. the roll
    of a narrow sample, while the pose itself, which the loop keeps averaging, is well within
    it); diverging when the translation or
    the rotation error norm has grown, each time by more than its epsilon, for ``k_grow``
    consecutive updates (the epsilons keep µm-level measurement noise from counting).
    Max iterations and device faults are the loop's business."""

    tol_t_mm: float = 0.002
    """Tolerance on |t - t*| (mm)."""
    tol_r_deg: float = 0.02
    """Tolerance on |θu| (deg)."""
    k: int = 3
    """Consecutive in-tolerance updates needed to call it converged."""
    criterion: Literal["each", "mean"] = "each"
    """Whether each of the last ``k`` errors, or their mean, must be within tolerance."""
    k_grow: int = 5
    """Consecutive growing updates that call it diverging."""
    grow_eps_mm: float = 0.005
    """A translation error norm counts as grown only when up by more than this (mm)."""
    grow_eps_deg: float = 0.05
    """A rotation error norm counts as grown only when up by more than this (deg)."""
    in_tolerance_count: int = dataclasses.field(default=0, init=False)
    """Current run of consecutive in-tolerance updates."""
    growth_count: int = dataclasses.field(default=0, init=False)
    """Current run of consecutive updates where an error norm grew."""
    _last: tuple[float, float] | None = dataclasses.field(default=None, init=False, repr=False)
    _growth: list[int] = dataclasses.field(default_factory=lambda: [0, 0], init=False, repr=False)
    _window: list[FloatArray] = dataclasses.field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.tol_t_mm > 0 and self.tol_r_deg > 0):
            raise ValueError("tolerances must be > 0")
        if not (self.k >= 1 and self.k_grow >= 1):
            raise ValueError("k and k_grow must be >= 1")
        if not (self.grow_eps_mm >= 0 and self.grow_eps_deg >= 0):
            raise ValueError("growth epsilons must be >= 0")

    def reset(self) -> None:
        self.in_tolerance_count = 0
        self.growth_count = 0
        self._last = None
        self._growth = [0, 0]
        self._window = []

    @staticmethod
    def _norms(e: FloatArray) -> tuple[float, float]:
        return float(np.linalg.norm(e[:3])), math.degrees(float(np.linalg.norm(e[3:])))

    def _within(self, norms: tuple[float, float]) -> bool:
        return norms[0] <= self.tol_t_mm and norms[1] <= self.tol_r_deg

    def update(self, e: npt.ArrayLike) -> ServoStatus:
        """Feed one error ``e`` (6,) in mm and rad; returns the status after it."""
        e = as_feature_error(e)
        norms = self._norms(e)
        if self.criterion == "each":
            inside = self._within(norms)
            self.in_tolerance_count = self.in_tolerance_count + 1 if inside else 0
        else:
            self._window = [*self._window[-(self.k - 1) :], e] if self.k > 1 else [e]
            mean = self._norms(np.mean(self._window, axis=0))
            full = len(self._window) == self.k
            self.in_tolerance_count = self.k if full and self._within(mean) else 0
        if self._last is not None:
            for i, eps in enumerate((self.grow_eps_mm, self.grow_eps_deg)):
                self._growth[i] = self._growth[i] + 1 if norms[i] > self._last[i] + eps else 0
        self._last = norms
        self.growth_count = max(self._growth)
        if self.in_tolerance_count >= self.k:
            return "converged"
        if self.growth_count >= self.k_grow:
            return "diverging"
        return "running"


def default_control_step_s(lambda_t: Gain, lambda_r: Gain) -> float:
    """``Δt = 1 / max(λt, λr)``: the faster component dead-beat, the slower without overshoot."""
    return 1.0 / max(max_gain(lambda_t), max_gain(lambda_r))


def check_control_step(lambda_t: Gain, lambda_r: Gain, dt_s: float) -> None:
    """Raise ValueError when the discrete loop would be unstable (``λΔt ≥ 2`` for a gain)."""
    if not dt_s > 0.0:
        raise ValueError(f"the control step must be > 0 s, got {dt_s}")
    for name, gain in (("lambda_t", lambda_t), ("lambda_r", lambda_r)):
        product = max_gain(gain) * dt_s
        if product >= 2.0:
            raise ValueError(
                f"unstable control step: {name} · dt = {max_gain(gain):g} x {dt_s:g} s = "
                f"{product:g} >= 2 (each step multiplies the error by 1 - λΔt); use "
                f"dt_s <= {1.0 / max_gain(gain):g} s for no overshoot"
            )
