"""What a step leaves of the error a scan on the reference's grid measured (issue 27): the
``fast`` plan's verdict may count that scan as the first of its series where what its step
leaves, at the rig's calibration bound, is within half the tolerance (``FastPlan.stepped``,
``FastParams.step_credit_share``).

A step of share ``s`` of the error (λΔt times its saturation factor) through a hand-eye
estimate off by up to ``δ`` maps the error to ``(I − s R_δ) e``, whose norm is at most
``|1 − s e^{iδ}| |e| = √(1 − 2 s cos δ + s²) |e|`` (SPEC §3; ``strategy``'s stability
argument), 0.035 |e| for a dead-beat step at δ = 2°. The rotation is about a pivot off by
up to ``calibration_mm`` from where the controller believes, which moves the sample by the
turn times that offset; and the hexapod repeats a pose to its repeatability, whatever the
step. What the scan's estimate got wrong is not in it: it is what the next scan of the
series, an independent one, checks (as the scan before a series' last one is checked by
it now)."""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class StepLeft:
    """The error a scan measured and what its step leaves of it at most."""

    t_mm: float
    """|t| the scan measured (mm; the DoF its shape tells)."""
    r_deg: float
    """|θu| the scan measured (deg)."""
    left_t_mm: float
    """|t| its step leaves at most."""
    left_r_deg: float
    """|θu| its step leaves at most."""

    def within(self, tol: tuple[float, float], *, share: float = 1.0) -> bool:
        """Whether what the step leaves is within ``share`` of the tolerances (mm, deg)."""
        return max(self.left_t_mm / tol[0], self.left_r_deg / tol[1]) <= share

    def words(self) -> str:
        return (
            f"one {self.t_mm * 1000:.1f} µm, {self.r_deg:.3f}° off whose step left at most "
            f"{self.left_t_mm * 1000:.1f} µm, {self.left_r_deg:.3f}° of it at the rig's "
            "calibration bound"
        )


def step_left(
    t_mm: float,
    r_deg: float,
    *,
    shares: tuple[float, float],
    calibration: tuple[float, float],
    repeatability_mm: float,
) -> StepLeft:
    """What a step of ``shares`` (translation, rotation) of a measured error (``t_mm``,
    ``r_deg``) leaves at most through a calibration off by up to ``calibration`` (deg, mm),
    on a hexapod repeating to ``repeatability_mm``."""
    c = math.cos(math.radians(calibration[0]))

    def kept(s: float) -> float:  # |1 − s e^{iδ}|
        return math.sqrt(max(1.0 - 2.0 * s * c + s * s, 0.0))

    turn_rad = shares[1] * math.radians(r_deg)
    left_t = kept(shares[0]) * t_mm + turn_rad * calibration[1] + repeatability_mm
    return StepLeft(t_mm=t_mm, r_deg=r_deg, left_t_mm=left_t, left_r_deg=kept(shares[1]) * r_deg)
