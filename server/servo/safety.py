"""What keeps a repositioning safe whatever a request asks: the rig's safety envelope, the
stability margin of the gains, and the gate that judges each pose estimate against what the
last step and the measured estimate noise explain. Pure functions and small state, in mm,
degrees and seconds.

**Stability margin.** The controller maps its twist to the robot through its hand-eye
estimate, which is off by a rotation of up to ``δ`` (the rig's calibration bound). Per step
the error then evolves as ``e ← (I - λΔt R_δ) e``, whose eigenvalues are ``1 - λΔt`` and
``1 - λΔt e^{±iδ}``. Requiring each to shrink the error by at least ``ρ`` per step
(``|1 - x e^{iδ}| ≤ ρ``, ``x = λΔt``) bounds ``x`` from above by
``x_max = cos δ + sqrt(ρ² - sin² δ)`` (δ = 2°, ρ = 0.8: 1.80; the bare ``x < 2`` holds only
for a perfect calibration, and leaves no margin: λΔt = 1.98 became a 4.6° → 17.9° limit
cycle with a 1° error). Small gains are slow, never unstable, so there is no lower bound.
The same ``ρ`` is what the oscillation test allows (an error flipping sign at every step must
at least halve in 6 steps: 0.8⁵ = 0.33).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray, rotation_from_theta_u, theta_u

__all__ = [
    "EstimateGate",
    "GateVerdict",
    "SafetyEnvelope",
    "max_gain_step",
]

_Q_NAMES = ("X", "Y", "Z", "U", "V", "W")


@dataclasses.dataclass(frozen=True)
class SafetyEnvelope:
    """A rig's safety settings (its rig file; never a request's): where a repositioning may
    take the robot and how far one step may go."""

    max_offset_mm: float = 10.0
    """Largest excursion of each of X, Y, Z from where the job started (mm)."""
    max_offset_deg: float = 30.0
    """Largest excursion of each of U, V, W from where the job started (deg)."""
    max_step_mm: float = 1.0
    """Largest pivot displacement of one control step (mm), whatever Δt."""
    max_step_deg: float = 5.0
    """Largest rotation of one control step (deg), whatever Δt."""
    calibration_error_deg: float = 2.0
    """Bound on the hand-eye calibration's rotation error (deg): the stability margin."""
    calibration_error_mm: float = 0.5
    """Bound on its translation error (mm): how far the pivot may be from where the
    controller believes (a rotation step then also moves the centroid)."""
    max_contraction: float = 0.8
    """Each error mode must shrink at least by this factor per step at the worst
    calibration error (the upper bound on λΔt)."""

    def __post_init__(self) -> None:
        positive = ("max_offset_mm", "max_offset_deg", "max_step_mm", "max_step_deg")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"the safety envelope's {name} must be > 0")
        if not 0.0 <= self.calibration_error_deg < 30.0 or self.calibration_error_mm < 0.0:
            raise ValueError("calibration error bounds must be >= 0 (and under 30°)")
        if not math.sin(math.radians(self.calibration_error_deg)) < self.max_contraction < 1.0:
            raise ValueError("max_contraction must lie in (sin δ, 1)")

    @property
    def max_gain_step(self) -> float:
        """The largest λΔt allowed (see the module docstring)."""
        return max_gain_step(self.calibration_error_deg, self.max_contraction)

    def offsets(self, q: npt.ArrayLike, q_start: npt.ArrayLike) -> FloatArray:
        return np.asarray(q, dtype=np.float64) - np.asarray(q_start, dtype=np.float64)

    def contains(self, q: npt.ArrayLike, q_start: npt.ArrayLike) -> bool:
        """True when ``q`` is within the envelope around ``q_start``."""
        d = np.abs(self.offsets(q, q_start))
        return bool(np.all(d[:3] <= self.max_offset_mm) and np.all(d[3:] <= self.max_offset_deg))

    def outside_words(self, q: npt.ArrayLike, q_start: npt.ArrayLike) -> str:
        """Which axes of ``q`` leave the envelope, in words."""
        d = self.offsets(q, q_start)
        parts = []
        for i, name in enumerate(_Q_NAMES):
            limit, unit = (self.max_offset_mm, "mm") if i < 3 else (self.max_offset_deg, "°")
            if abs(d[i]) > limit:
                parts.append(f"{name} {d[i]:+.2f} {unit} (limit ±{limit:g} {unit})")
        return ", ".join(parts)

    def describe(self) -> str:
        return (
            f"±{self.max_offset_mm:g} mm and ±{self.max_offset_deg:g}° per axis around the "
            "start pose"
        )


#: A give-up whose estimates' own σ along the jump's rotation is at least this (deg) blames
#: the shape's weak DoF, not the segmentation (``GateVerdict.words``): a well told rotation's
#: σ is 0.01-0.05°, the ant's roll from its first views 0.95°.
WEAK_JUMP_DEG = 0.25
#: ... unless the last of them finds less than this share of the reference's surface again
#: (``VerifyParams.verdict_coverage``: what a verdict needs): then the sample itself is in
#: doubt (an outside tester's case: the fly's reference with an ant put back, 28 % found
#: again, was told to "take the reference on a finer grid"), the weak DoF said beside it.
WEAK_MIN_MATCHED = 0.6


def max_gain_step(calibration_error_deg: float, max_contraction: float) -> float:
    """``x_max = cos δ + sqrt(ρ² - sin² δ)``: the largest λΔt for which every error mode
    shrinks by at least ``ρ`` per step under a calibration rotation error up to ``δ``."""
    d = math.radians(calibration_error_deg)
    rho = max_contraction
    if not math.sin(d) < rho:
        raise ValueError("the contraction bound must exceed sin δ")
    return math.cos(d) + math.sqrt(rho * rho - math.sin(d) ** 2)


@dataclasses.dataclass(frozen=True)
class GateVerdict:
    """How one pose estimate compares with what was predicted for it."""

    accepted: bool
    innovation_mm: float
    """Distance of the estimated centroid from its prediction (mm)."""
    innovation_deg: float
    """Angle between the estimated orientation and its prediction (deg)."""
    bound_mm: float
    """What the step and the measured noise explain (mm)."""
    bound_deg: float
    hard: bool = False
    """Beyond the hard limits (a frame flip, another sample): never retried."""
    reanchored: bool = False
    """Accepted although off its prediction: the last ``max_rejections`` estimates, taken
    without the robot moving, agreed with each other, so the sample really is there (it
    moved on the platform, or the earlier estimate was the glitch)."""
    give_up: bool = False
    """``max_rejections`` rejected estimates in a row that disagree with each other too."""
    own_deg: float = 0.0
    """The estimates' own σ along the jump's rotation (their covariance, ``pose_cov``: the
    last accepted one's and this one's): large where the shape tells that DoF weakly."""

    def words(self, rejections: int, *, matched: float | None = None) -> str:
        """Why the loop gives up after ``rejections`` rejected estimates in a row; ``matched``:
        the share of the reference's surface the last one found again (None: not told)."""
        what = (
            f"the pose estimate jumped {self.innovation_mm * 1000:.0f} µm and "
            f"{self.innovation_deg:.2f}° from where the last step should have put it (the step "
            f"and the measured estimate noise explain {self.bound_mm * 1000:.0f} µm and "
            f"{self.bound_deg:.2f}°)"
        )
        if self.hard:
            return (
                f"{what}: a frame flip, a different sample, or a robot that does not move as "
                "its hand-eye calibration says; not guessing. Check the sample on the platform, "
                "that it is the one of this reference, and the calibration"
            )
        if self.own_deg >= WEAK_JUMP_DEG:
            weak = (
                f"{what}, {rejections} times in a row, and these estimates disagree with each "
                f"other as well: they scatter along a rotation the sample's shape tells only "
                f"weakly from this view (their own σ along it: {self.own_deg:.2f}°)"
            )
            if matched is not None and matched < WEAK_MIN_MATCHED:
                return (
                    f"{weak}, and the last finds only {100 * matched:.0f} % of the reference's "
                    "surface again: the sample on the platform may be another one, turned "
                    "over, changed or partly hidden; not guessing. Check that it is this "
                    "reference's, right side up and uncovered, put it back nearer its "
                    "reference pose, and start again"
                )
            return (
                f"{weak}; not guessing. Put the sample back nearer its reference pose, or take "
                "the reference on a finer grid"
            )
        return (
            f"{what}, {rejections} times in a row, and these estimates disagree with each other "
            "as well: the segmentation is unreliable (the sample changed, is badly in view, or "
            "something else is on the platform); not guessing. Check the sample and start again"
        )


@dataclasses.dataclass
class EstimateGate:
    """Judges each pose estimate against its prediction (the last accepted estimate moved
    by the steps commanded since), with a bound that grows with the commanded motion (the
    calibration error makes a step land a little off) and with the estimate noise measured
    in this run (a robust scale of the innovations that motion does not explain).

    A glitch (one bad segmentation: 1386 → 1260 points, the estimate 119 µm off under 3 µm
    of noise) is rejected and the volume taken again instead of being servoed to. After
    ``max_rejections`` in a row (taken without moving) the rejected estimates are judged among
    themselves: if they agree, the sample really is there and the gate re-anchors on it; if
    not, the loop gives up (the segmentation is unreliable)."""

    envelope: SafetyEnvelope = dataclasses.field(default_factory=SafetyEnvelope)
    floor_mm: float = 0.03
    """Innovation always tolerated (mm): well above the hexapod's repeatability and a good
    estimate's noise, well below a segmentation glitch (119 µm)."""
    floor_deg: float = 1.0
    """Likewise in rotation (deg): a narrow sample's roll (the ant's) is noisy to ±1° far from
    its reference, where the view differs most."""
    k_sigma: float = 6.0
    """How many measured noise scales an innovation may exceed the motion's part by."""
    view_lever_mm: float = 2.0
    """How far the estimated centroid may shift per radian the sample turns, beyond the
    pivot's calibration error: the visible surface changes with the view (mm/rad)."""
    view_fraction: float = 0.5
    """Likewise, the share of a commanded rotation the estimated orientation may miss by."""
    hard_mm: float = 0.5
    """Beyond this unexplained displacement the estimate is wrong, not noisy (mm)."""
    hard_deg: float = 30.0
    """Likewise in rotation (deg)."""
    history: int = 20
    """Innovations the noise scale is measured over."""
    max_rejections: int = 3
    """Rejected estimates in a row after which they are judged among themselves."""
    own_sigmas: float = 4.0
    """How many of the estimates' own σ along the jump (their covariance's, the last
    accepted one's and this one's) an innovation may exceed the motion's part by: a weakly
    told DoF (the ant's roll, σ 0.95° from its first view, 3° off) scatters by it, where
    the run's measured noise and ``floor_deg`` allow ~1.2°."""
    _excess: deque[tuple[float, float]] = dataclasses.field(init=False, repr=False)
    _rejected: list[FloatArray] = dataclasses.field(default_factory=list, init=False, repr=False)
    _predicted: FloatArray | None = dataclasses.field(default=None, init=False, repr=False)
    _predicted_cov: FloatArray | None = dataclasses.field(default=None, init=False, repr=False)
    _motion: tuple[float, float] = dataclasses.field(default=(0.0, 0.0), init=False, repr=False)

    def __post_init__(self) -> None:
        self._excess = deque(maxlen=self.history)

    def sigma(self) -> tuple[float, float]:
        """Measured noise scale of the innovations motion does not explain (mm, deg): a
        median, so that a glitch among them does not raise it; 0 before 3 samples."""
        if len(self._excess) < 3:
            return 0.0, 0.0
        a = np.array(self._excess)
        return float(1.4826 * np.median(a[:, 0])), float(1.4826 * np.median(a[:, 1]))

    def judge(self, T_oct_sample: npt.ArrayLike, *, cov: FloatArray | None = None) -> GateVerdict:
        """Compare an estimate with the prediction (accepted when there is none yet).
        ``cov``: its covariance (6, 6; mm, deg: ``PoseQuality.pose_cov``), if it has one."""
        T = np.asarray(T_oct_sample, dtype=np.float64)
        if self._predicted is None:
            return GateVerdict(True, 0.0, 0.0, math.inf, math.inf)
        d_mm, d_deg = _distance(self._predicted, T)
        own_mm, own_deg = _own_std(self._predicted, T, self._predicted_cov, cov)
        env = self.envelope
        move_mm, move_deg = self._motion
        # A step lands off by the calibration's rotation error (+5 % for the rest), and a turn
        # about a pivot that is not where the controller believes also moves the centroid.
        rel = 2.0 * math.sin(math.radians(env.calibration_error_deg) / 2.0) + 0.05
        lever_mm = env.calibration_error_mm + self.view_lever_mm
        explained_mm = rel * move_mm + lever_mm * math.radians(move_deg)
        explained_deg = (rel + self.view_fraction) * move_deg
        s_mm, s_deg = self.sigma()
        bound_mm = explained_mm + max(self.k_sigma * s_mm, self.floor_mm, self.own_sigmas * own_mm)
        bound_deg = explained_deg + max(
            self.k_sigma * s_deg, self.floor_deg, self.own_sigmas * own_deg
        )
        hard = d_mm > explained_mm + self.hard_mm or d_deg > explained_deg + self.hard_deg
        accepted = not hard and d_mm <= bound_mm and d_deg <= bound_deg
        if not hard:  # every innovation informs the (median) noise scale
            self._excess.append((max(d_mm - explained_mm, 0.0), max(d_deg - explained_deg, 0.0)))
        verdict = GateVerdict(
            accepted, d_mm, d_deg, bound_mm, bound_deg, hard=hard, own_deg=own_deg
        )
        if accepted or hard:
            self._rejected.clear()
            return verdict
        # No move follows a rejection: the next estimates see the same physical pose.
        self._rejected.append(T)
        if len(self._rejected) < self.max_rejections:
            return verdict
        noise_mm = bound_mm - explained_mm
        noise_deg = bound_deg - explained_deg
        agree = all(
            _distance(R, T)[0] <= noise_mm and _distance(R, T)[1] <= noise_deg
            for R in self._rejected[:-1]
        )
        self._rejected.clear()
        return dataclasses.replace(verdict, accepted=agree, reanchored=agree, give_up=not agree)

    @property
    def predicted(self) -> FloatArray | None:
        """Where the next estimate should find the sample (``predict``; None: no prediction)."""
        return None if self._predicted is None else self._predicted.copy()

    def forget(self) -> None:
        """No prediction for the next estimate (judged like a first one): after a step taken
        from an estimate the gate did not judge (a cut-off cloud at the field of view's border,
        brought into view)."""
        self._predicted = None
        self._predicted_cov = None
        self._rejected.clear()

    def predict(
        self,
        T_oct_sample: npt.ArrayLike,
        *,
        centroid_step_mm: npt.ArrayLike,
        rotation_step_rad: npt.ArrayLike,
        cov: FloatArray | None = None,
    ) -> None:
        """After a commanded step from the accepted estimate ``T_oct_sample``: the centroid
        moves by ``centroid_step_mm`` and the body turns by ``rotation_step_rad`` (θu, oct
        frame) about it. Pass zeros when nothing moves. ``cov``: that estimate's covariance
        (6, 6; mm, deg), carried to the prediction (the step adds its own, ``explained``)."""
        self._predicted_cov = None if cov is None else np.asarray(cov, dtype=np.float64)
        T = np.array(T_oct_sample, dtype=np.float64)
        w = np.asarray(rotation_step_rad, dtype=np.float64)
        P = T.copy()
        P[:3, :3] = rotation_from_theta_u(w) @ T[:3, :3]
        P[:3, 3] = T[:3, 3] + np.asarray(centroid_step_mm, dtype=np.float64)
        self._predicted = P
        self._motion = (
            float(np.linalg.norm(centroid_step_mm)),
            math.degrees(float(np.linalg.norm(w))),
        )


def _own_std(
    T_a: FloatArray, T_b: FloatArray, cov_a: FloatArray | None, cov_b: FloatArray | None
) -> tuple[float, float]:
    """The σ (mm, deg) of two estimates' difference along its own direction, from their
    covariances (6, 6; mm, deg; 0 where either has none): where the shape tells a DoF
    weakly, its estimates' jumps lie along it and are what they say."""
    if cov_a is None or cov_b is None or cov_a.shape != (6, 6) or cov_b.shape != (6, 6):
        return 0.0, 0.0
    C = cov_a + cov_b
    if not np.all(np.isfinite(C)):
        return 0.0, 0.0
    dt = T_b[:3, 3] - T_a[:3, 3]
    dw = np.degrees(theta_u(T_b[:3, :3] @ T_a[:3, :3].T))
    out = []
    for v, block in ((dt, C[:3, :3]), (dw, C[3:, 3:])):
        n = float(np.linalg.norm(v))
        out.append(0.0 if n <= 0.0 else math.sqrt(max(float(v @ block @ v) / n**2, 0.0)))
    return out[0], out[1]


def _distance(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    """Centroid distance (mm) and rotation angle (deg) between two sample poses."""
    d_deg = math.degrees(float(np.linalg.norm(theta_u(T_b[:3, :3] @ T_a[:3, :3].T))))
    return float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3])), d_deg
