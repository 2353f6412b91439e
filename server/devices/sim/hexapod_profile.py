"""The simulated hexapod's datasheet (``HexapodProfile``: travel, resolution, repeatability,
speed, settling; ``SF3000_BS``, a PI SpaceFAB SF-3000 BS as the paper describes it) and the
record of a move that arrived (``CompletedMove``, which the simulated scanner rings after):
``hexapod.SimulatedHexapod``'s, re-exported there."""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import HexapodLimits, axis_tuple
from server.geometry.transforms import FloatArray

__all__ = ["SF3000_BS", "CompletedMove", "HexapodProfile"]


@dataclasses.dataclass(frozen=True)
class HexapodProfile:
    """Travel, resolution, repeatability and speed of a hexapod.

    The default is a PI SpaceFAB SF-3000 BS as the paper describes it (III-B), except for
    the rotation range: the datasheet's ±10° cannot reach the paper's initial errors (up to
    23.6° about z, 14.2° about y once written as U, V, W), so this profile allows ±18° for
    U and V and ±30° for W (about 1.25 times the largest need of table2.json).

    Move time: each axis at its top speed, the slowest one sets the travel (they arrive
    together), then ``settle_s``. No acceleration ramp: PI publishes no acceleration for the
    SF-3000 BS, and at the loop's step sizes (≤ 1 mm, ≤ 2°) the settling dominates a move."""

    name: str = "PI SpaceFAB SF-3000 BS (simulated)"
    """Shown by the console."""
    travel_mm: tuple[float, float, float] = (50.0, 100.0, 12.7)
    """Full travel of X, Y, Z, centred on home (so ±25, ±50, ±6.35 mm)."""
    rotation_range_deg: tuple[float, float, float] = (36.0, 36.0, 60.0)
    """Full range of U, V, W, centred on home (so ±18, ±18, ±30°)."""
    resolution_mm: float = 0.0002
    """Smallest step of X, Y, Z (0.2 µm)."""
    resolution_deg: float = 0.0005
    """Smallest step of U, V, W."""
    repeatability_mm: float = 0.0005
    """Half-width of the uniform arrival error of X, Y, Z (±0.5 µm)."""
    repeatability_deg: float = 0.0011
    """Half-width of the uniform arrival error of U, V, W (±0.0011°)."""
    max_speed_mm_s: float = 10.0
    """Top speed of each of X, Y, Z, and of the pivot in a twist."""
    max_speed_deg_s: float = 10.0
    """Top speed of each of U, V, W, and the norm of ω in a twist."""
    pivot_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Default pivot in platform coordinates: the platform's top centre."""
    settle_s: float = 0.15
    """Time from the end of the travel until the platform is on target within its
    repeatability (the controller's on-target state: the position error has stayed inside a
    settling window for a dwell time). Not a datasheet figure: a motor-driven hexapod's struts
    ring at some tens of Hz and need a few periods to die down to ±0.5 µm, about 0.1–0.2 s;
    measure it on the real rig (time from the end of MOV until ONT? reports on target)."""

    def travel_s(self, delta_q: npt.ArrayLike) -> float:
        """Travel time of an axis displacement (mm x3, deg x3): its slowest axis at top speed."""
        d = np.abs(np.asarray(delta_q, dtype=np.float64))
        return float(np.max(d / self.max_speed))

    def move_s(self, delta_q: npt.ArrayLike) -> float:
        """Rig time of a move: its travel plus the settling (nothing for a null move)."""
        travel = self.travel_s(delta_q)
        return travel + self.settle_s if travel > 0.0 else 0.0

    @property
    def limits(self) -> HexapodLimits:
        half = np.concatenate([self.travel_mm, self.rotation_range_deg]) / 2.0
        return HexapodLimits(
            q_min=axis_tuple(-half),
            q_max=axis_tuple(half),
            max_speed_mm_s=self.max_speed_mm_s,
            max_speed_deg_s=self.max_speed_deg_s,
        )

    @property
    def resolution(self) -> FloatArray:
        """Per-axis step (mm, mm, mm, deg, deg, deg)."""
        return np.repeat([self.resolution_mm, self.resolution_deg], 3)

    @property
    def repeatability(self) -> FloatArray:
        """Per-axis half-width of the arrival error."""
        return np.repeat([self.repeatability_mm, self.repeatability_deg], 3)

    @property
    def max_speed(self) -> FloatArray:
        """Per-axis top speed (mm/s, mm/s, mm/s, deg/s, deg/s, deg/s)."""
        return np.repeat([self.max_speed_mm_s, self.max_speed_deg_s], 3)


SF3000_BS = HexapodProfile()


@dataclasses.dataclass(frozen=True)
class CompletedMove:
    """A move that arrived (reported axis positions; the truth differs by the repeatability)."""

    end_s: float
    """Rig time at the end of its travel, before the settling wait."""
    q_start: FloatArray
    q_end: FloatArray
    pivot_mm: FloatArray
