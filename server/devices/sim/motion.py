"""Motion of the sample under the beam *during* a C-scan (``rig`` realism, SPEC §4): each
A-scan sits at its own time on the rig clock and sees the scene shifted by the motion at
that time.

- **Table vibration**: one narrow-band line per axis, a sinusoid at ``vibration_hz`` of rms
  ``vibration_um`` along the beam (axial) and ``vibration_lateral`` times that across it,
  with a phase per axis drawn per session (continuous in rig time, so an acquisition starts
  wherever the oscillation happens to be). Floor vibration in a lab building is a set of
  narrow structural lines of a few to a few tens of Hz (Ungar & Gordon's vibration criteria:
  a general lab's VC-A of 50 µm/s rms per one-third-octave band is 0.8 µm rms at 10 Hz; VC-C,
  12.5 µm/s, 0.2 µm); what reaches the OCT head relative to the platform depends on the
  posts and the hexapod's struts. Mostly axial: floors and slabs flex vertically, and the
  scanner looks down.
- **Hexapod settling**: after each move, the platform rings as a damped sinusoid along the
  move's direction at the sample, ``settle_um`` at the end of the travel (never more than the
  move itself: a second-order system's step response overshoots less than the step),
  ``settle_hz`` and decay time ``settle_tau_s``. The controller waits until the ring is
  within its ±0.5 µm on-target window (``SimulatedRig``'s settling wait, on the rig clock:
  a move of a few µm settles in tens of ms), at most the hexapod profile's ``settle_s``,
  0.15 s, the time the default decay takes from 4 µm into the window.
- **Creep**: the slow drift of the sample relative to the scanner (thermal drift of the rig,
  creep of the mount), ``creep_um_per_min`` along a direction drawn per session, now taken at
  each A-scan's time (a C-scan sees its slope).

The true pose (``SimulatedRig.true_T_oct_sample``) includes the creep so far but not the
zero-mean vibration and settling."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class ScanMotion:
    """The motion a ``rig`` scanner sees within its C-scans (defaults: ``RigRealism``'s)."""

    vibration_um: float = 0.3
    """Rms of the table vibration along the beam (axial), µm."""
    vibration_hz: float = 10.0
    """Frequency of the vibration's line."""
    vibration_lateral: float = 0.5
    """Lateral rms per axis as a fraction of the axial."""
    settle_um: float = 4.0
    """Amplitude of the hexapod's ringing at the end of a move's travel, µm (at most the
    move's own displacement at the sample)."""
    settle_hz: float = 20.0
    """Frequency of the ringing (a motor-driven hexapod's struts under a light payload:
    tens of Hz)."""
    settle_tau_s: float = 0.072
    """Decay time of the ringing's envelope: 4 µm decays to 0.5 µm (the repeatability, the
    controller's on-target window) in 0.15 s, the profile's settling wait."""
    creep_um_per_min: float = 1.0
    """Slow drift (thermal, creep of the mount) along a direction drawn per session."""

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> ScanMotion:
        """This motion with the keys of ``overrides`` (an ``artefacts`` object's ``motion``:
        ``vibration_um``, ``vibration_hz``, ``settle_um``, ``creep_um_per_min``, or any other
        field) replaced; an unknown key or a negative value is refused in words."""
        if not overrides:
            return self
        fields = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(
                f"unknown motion key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
            )
        values = {k: float(v) for k, v in overrides.items()}
        bad = [k for k, v in values.items() if not (math.isfinite(v) and v >= 0.0)]
        if bad or values.get("settle_tau_s", 1.0) == 0.0:
            raise ValueError(f"motion keys must be finite and not negative: {', '.join(bad)}")
        return dataclasses.replace(self, **values)


@dataclasses.dataclass(frozen=True)
class MoveEnd:
    """The last hexapod move, as the scanner needs it to ring: when and where it ended."""

    end_s: float
    """Rig time at the end of its travel (before the controller's settling wait)."""
    displacement_oct_mm: F64
    """(3,) how far the sample moved (its centre, oct frame)."""


@runtime_checkable
class MotionSource(Protocol):
    """A scene whose mover reports its last move (the simulated rig)."""

    def last_move_oct(self) -> MoveEnd | None: ...


@dataclasses.dataclass(frozen=True)
class MotionDraws:
    """What a session draws once: the vibration's phases and the creep's direction."""

    phases_rad: F64
    """(3,) phase of each axis's line."""
    creep_direction: F64
    """(3,) unit vector."""

    @staticmethod
    def draw(rng: np.random.Generator, creep_direction: F64) -> MotionDraws:
        return MotionDraws(rng.uniform(0.0, 2.0 * math.pi, 3), np.asarray(creep_direction, float))


def ascan_times_s(
    shape: tuple[int, int], *, start_s: float, line_rate_hz: float, flyback_s: float
) -> F64:
    """(nx, ny) rig time of each A-scan's centre: x is the fast axis, a B-scan per y, each
    followed by the fly-back (as ``ScanTiming.acquisition_s`` counts them)."""
    nx, ny = shape
    line_s = 1.0 / line_rate_hz
    fast = (np.arange(nx) + 0.5) * line_s
    slow = np.arange(ny) * (nx * line_s + flyback_s)
    return start_s + fast[:, None] + slow[None, :]


def creep_mm(t_s: F64 | float, *, motion: ScanMotion, draws: MotionDraws) -> F64:
    """(…, 3) the creep at rig time ``t_s``: part of the true pose."""
    speed = motion.creep_um_per_min / 60.0 / 1000.0
    return np.asarray(t_s, dtype=np.float64)[..., None] * speed * draws.creep_direction


def vibration_mm(t_s: F64, *, motion: ScanMotion, draws: MotionDraws) -> F64:
    """(…, 3) the table's vibration at ``t_s``: √2·rms·sin(2π f t + φ) per axis."""
    lat = motion.vibration_lateral
    amp = math.sqrt(2.0) * motion.vibration_um / 1000.0 * np.array([lat, lat, 1.0])
    w = 2.0 * math.pi * motion.vibration_hz
    return amp * np.sin(w * np.asarray(t_s, dtype=np.float64)[..., None] + draws.phases_rad)


def settle_mm(t_s: F64, *, motion: ScanMotion, move: MoveEnd | None) -> F64:
    """(…, 3) the ringing after ``move`` at ``t_s``: A·exp(-Δt/τ)·cos(2π f Δt) along the
    move, Δt from the end of its travel, A = min(``settle_um``, the move's length)."""
    t = np.asarray(t_s, dtype=np.float64)
    out = np.zeros((*t.shape, 3))
    if move is None or motion.settle_um <= 0.0:
        return out
    d = np.asarray(move.displacement_oct_mm, dtype=np.float64)
    length_mm = float(np.linalg.norm(d))
    if length_mm <= 0.0:
        return out
    amp_mm = min(motion.settle_um / 1000.0, length_mm)
    dt = np.maximum(t - move.end_s, 0.0)
    ring = np.exp(-dt / motion.settle_tau_s) * np.cos(2.0 * math.pi * motion.settle_hz * dt)
    return (amp_mm * ring)[..., None] * (d / length_mm)


def scan_offsets_mm(
    times_s: F64, *, motion: ScanMotion, draws: MotionDraws, move: MoveEnd | None
) -> F64:
    """(…, 3) the scene's offset at each A-scan's time: vibration, settling and creep."""
    return (
        vibration_mm(times_s, motion=motion, draws=draws)
        + settle_mm(times_s, motion=motion, move=move)
        + creep_mm(times_s, motion=motion, draws=draws)
    )
