"""Device ports: the typed interfaces the servo loop and the API talk to.

The loop never knows whether a driver is simulated: every adapter (simulator, replay, real
SDK) implements these Protocols. Units at this boundary: mm, degrees, seconds, µm for voxels.

Time: a rig spends it acquiring, moving, settling and waiting for the computer. A device that
keeps rig time exposes it as ``clock`` (a ``RigClock``): the simulators share one simulated
clock per rig (``server.devices.clock``); real devices use the wall clock.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import enum
from collections.abc import Iterable
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from server.devices.presets import ScanPreset


class DeviceError(RuntimeError):
    """A device refused a command or failed; the loop stops on it rather than guessing."""


class DeviceTimeout(DeviceError):
    """A device did not answer in time."""


class HexapodLimitError(DeviceError):
    """A move would leave the workspace or exceed a velocity limit; the platform did not move."""


class HexapodFaultError(DeviceError):
    """The hexapod is in a fault state (after a stop, a limit violation or a hardware error)
    and refuses moves until ``clear_fault()``."""


class DeviceState(enum.StrEnum):
    """Where a device is in its lifecycle, the same for every driver (``server.devices.
    lifecycle`` keeps it and checks its transitions; ros2_control's hardware components have
    the same ladder: unconfigured, inactive, active, and an error handler).

    ``disconnected`` → ``connected`` (the link is up) → ``ready`` (configured: it takes
    commands) ⇄ ``active`` (a move or an acquisition in progress); ``faulted`` from any of
    them, until cleared. A fault does not hide the link: a faulted device still says whether
    it is ``connected``."""

    DISCONNECTED = "disconnected"
    """No link: never connected, closed, or lost (a faulted device may be disconnected too)."""
    CONNECTED = "connected"
    """The link is up, the start-up (servo, reference, pivot, patterns…) not done yet."""
    READY = "ready"
    """Configured and idle: it takes a move or an acquisition."""
    ACTIVE = "active"
    """A move or an acquisition is in progress."""
    FAULTED = "faulted"
    """It refuses commands until its fault is cleared (``fault`` says why)."""


RigTimeCause = Literal["acquisition", "move", "settle", "compute", "idle"]
"""What a rig clock's time went to: a scan's A-scans, a move's travel, the settling wait
after it, the computer's work the rig waits for, or nothing the rig does (an operator's
hands, a test's wait: time that passes all the same)."""

AcquisitionKind = Literal["full", "window", "coarse"]
"""An acquisition's pattern: the scanner's own grid, a window of it, or a coarser grid."""


@runtime_checkable
class RigClock(Protocol):
    """The rig's time, in seconds from an arbitrary origin (differences are what count).

    A wall clock passes by itself; a simulated one moves only when a simulated device (or the
    loop, for its compute) spends time on it."""

    def now_s(self) -> float:
        """Seconds on this clock now."""
        ...

    def advance(
        self,
        seconds: float,
        *,
        cause: RigTimeCause = "idle",
        pattern: AcquisitionKind | None = None,
    ) -> None:
        """Account for ``seconds`` the rig spent that the clock cannot see by itself (a
        simulated acquisition, move or the computer's work) on ``cause`` (an acquisition on
        its ``pattern``'s kind): a simulated clock moves on by them and books them to it; a
        wall clock ignores the call, since that time has already passed."""
        ...


@dataclasses.dataclass(frozen=True)
class Volume:
    """One C-scan."""

    data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16]
    """Log-scaled intensity, shape (nx, ny, nz): x = fast scan axis, y = slow scan, z = depth."""
    voxel_size_um: tuple[float, float, float]
    """Voxel pitch along x, y, z in µm. Voxel (i, j, k) spans [i, i+1) x pitch from
    ``origin_mm``, the volume's first voxel corner."""
    acquired_at: dt.datetime
    """Acquisition time (UTC)."""
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Device settings and provenance (preset, seed, driver name, …); JSON-serialisable."""
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The first voxel corner in the ``oct`` frame (mm): the frame's origin for the configured
    grid and its coarser ones, elsewhere for a region of interest (``RegionPattern``)."""

    @property
    def shape(self) -> tuple[int, int, int]:
        nx, ny, nz = self.data.shape
        return (nx, ny, nz)

    @property
    def fov_mm(self) -> tuple[float, float, float]:
        """Field of view (extent of the grid) in mm."""
        (nx, ny, nz), (sx, sy, sz) = self.shape, self.voxel_size_um
        return nx * sx / 1000.0, ny * sy / 1000.0, nz * sz / 1000.0


@runtime_checkable
class OctScanner(Protocol):
    """An OCT scanner that acquires C-scans in its fixed ``oct`` frame."""

    name: str
    """Driver name, e.g. ``"simulated"`` or ``"thorlabs-spectralradar"``."""
    simulated: bool
    """True for a simulator or replay: the console says so."""

    @property
    def state(self) -> DeviceState:
        """Its lifecycle state (``active`` while an acquisition is in progress)."""
        ...

    @property
    def connected(self) -> bool:
        """Whether its link is up (``state`` is not ``disconnected``)."""
        ...

    @property
    def shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz) of the volumes it acquires."""
        ...

    @property
    def voxel_size_um(self) -> tuple[float, float, float]: ...

    def acquire(self) -> Volume:
        """Acquire one C-scan of the configured grid (blocking). Raises DeviceError /
        DeviceTimeout."""
        ...


@runtime_checkable
class PatternScanner(OctScanner, Protocol):
    """A scanner that takes a scan pattern per acquisition (as the Thorlabs SDK allows): a
    coarser A-scan grid over the same field of view, at its own acquisition time."""

    @property
    def patterns(self) -> tuple[ScanPreset, ...]:
        """The grids ``acquire_pattern`` takes (the configured one included)."""
        ...

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        """Acquire one C-scan on ``pattern``'s grid (one of ``patterns``); raises ValueError
        for another, DeviceError / DeviceTimeout as ``acquire``."""
        ...


@runtime_checkable
class _TakesPatterns(Protocol):
    """What ``takes_regions`` and ``scan_patterns`` look for: the pattern members only, so a
    wrapper or a test double that does not (yet) report a ``state`` keeps its patterns."""

    @property
    def patterns(self) -> tuple[ScanPreset, ...]: ...

    def acquire_pattern(self, pattern: ScanPreset) -> Volume: ...


def takes_regions(scanner: OctScanner) -> bool:
    """Whether ``scanner``'s ``acquire_pattern`` also takes a ``RegionPattern``: a window of
    its configured grid (the simulator), or any region its probe reaches (Thorlabs)."""
    return isinstance(scanner, _TakesPatterns) and bool(getattr(scanner, "takes_regions", False))


def scan_patterns(scanner: OctScanner) -> tuple[ScanPreset, ...]:
    """The patterns ``scanner`` can acquire: its own grid only, unless it is a
    ``PatternScanner``."""
    if isinstance(scanner, _TakesPatterns):
        return scanner.patterns
    return ()


AxisName = Literal["X", "Y", "Z", "U", "V", "W"]
#: Six axis values ``q = (X, Y, Z, U, V, W)``: mm, mm, mm, deg, deg, deg.
AxisTuple = tuple[float, float, float, float, float, float]


def axis_tuple(values: Iterable[float]) -> AxisTuple:
    """Six numbers (an array, a controller's answers) as an ``AxisTuple`` of floats."""
    x, y, z, u, v, w = (float(a) for a in values)
    return x, y, z, u, v, w


@dataclasses.dataclass(frozen=True)
class HexapodLimits:
    """Workspace and velocity limits of a hexapod, in its own coordinates.

    ``q = (X, Y, Z, U, V, W)``: X, Y, Z in mm, U, V, W in degrees (PI's GCS axes)."""

    q_min: AxisTuple
    """Lower travel limit per axis (mm, mm, mm, deg, deg, deg)."""
    q_max: AxisTuple
    """Upper travel limit per axis."""
    max_speed_mm_s: float
    """Largest linear speed of the pivot point."""
    max_speed_deg_s: float
    """Largest angular speed (norm of ω)."""

    def contains(self, q: npt.ArrayLike) -> bool:
        """True when q lies within the travel limits."""
        qa = np.asarray(q, dtype=np.float64)
        return bool(np.all(qa >= np.asarray(self.q_min)) and np.all(qa <= np.asarray(self.q_max)))

    def beyond_words(self, q: npt.ArrayLike) -> list[str]:
        """Each axis of ``q`` outside its travel, in words: "W would be 30.3° (limits −30 to
        30°)"."""
        qa = np.asarray(q, dtype=np.float64)
        return [
            f"{axis} would be {qa[i]:.3f} {unit} (limits {self.q_min[i]:g} to "
            f"{self.q_max[i]:g} {unit})"
            for i, (axis, unit) in enumerate(zip("XYZUVW", ("mm",) * 3 + ("°",) * 3, strict=True))
            if not self.q_min[i] <= qa[i] <= self.q_max[i]
        ]


@dataclasses.dataclass(frozen=True)
class HaltReport:
    """What a stop reached: the controller's own word that nothing moves, or why it has none.

    An operator is told "halted" only when ``confirmed``: a stop sent on a lost link, or to a
    controller that does not answer, may not have reached the robot."""

    confirmed: bool
    """True when the controller answered, after the stop, that no axis moves."""
    detail: str
    """In words: how the halt was confirmed, or why it could not be (and what to do)."""
    q: AxisTuple | None = None
    """The axis positions the controller reported after the halt (None when unread)."""


@runtime_checkable
class Hexapod(Protocol):
    """A 6-DoF platform. The sample is fixed on its moving platform.

    Relative moves are given as the displacement of the *pivot point* and a rotation about it,
    both in the ``base`` frame; the platform pose is ``T_base_platform``."""

    name: str
    simulated: bool

    @property
    def state(self) -> DeviceState:
        """Its lifecycle state (``active`` while a move is in progress, ``faulted`` until
        ``clear_fault()``)."""
        ...

    @property
    def connected(self) -> bool:
        """Whether its link is up (a faulted hexapod may still be connected)."""
        ...

    @property
    def limits(self) -> HexapodLimits: ...

    @property
    def pivot_mm(self) -> npt.NDArray[np.float64]:
        """Pivot point in platform coordinates (moves with the platform)."""
        ...

    @property
    def fault(self) -> str | None:
        """None when ready, else why it is faulted."""
        ...

    def q(self) -> npt.NDArray[np.float64]:
        """Current axis positions (X, Y, Z mm, U, V, W deg), as the controller reports them."""
        ...

    def T_base_platform(self) -> npt.NDArray[np.float64]:
        """Current platform pose from the reported axis positions (4x4, mm)."""
        ...

    def pivot_in_base_mm(self) -> npt.NDArray[np.float64]:
        """Where the pivot point is now, in the base frame."""
        ...

    def move_relative(self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike) -> None:
        """Displace the pivot by ``translation_mm`` and rotate the platform by the θu vector
        ``rotation_deg`` about the pivot, both in the base frame. Returns once the platform
        has arrived and settled (on target within its repeatability), so that a C-scan taken
        next sees a still sample; a real adapter waits for the controller's on-target state.
        Raises HexapodLimitError (and does not move) if the target leaves the workspace."""
        ...

    def move_twist(self, *, v_mm_s: npt.ArrayLike, omega_deg_s: npt.ArrayLike, dt_s: float) -> None:
        """Apply the pivot twist (v, ω) in the base frame for ``dt_s`` seconds; returns settled,
        as ``move_relative``. Raises HexapodLimitError (and does not move) if it exceeds a
        velocity or workspace limit."""
        ...

    def move_absolute(self, q: npt.ArrayLike) -> None:
        """Move to axis positions q; returns settled, as ``move_relative``. Raises
        HexapodLimitError outside the workspace."""
        ...

    def q_after_relative(
        self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> npt.NDArray[np.float64]:
        """The axis positions a relative move would reach (no motion); for clipping."""
        ...

    def stop(self) -> HaltReport:
        """Halt now, whatever else is in progress: any move ends and no move starts after it
        (a move's fault check and its command are one step against a stop); the hexapod
        stays faulted until cleared. Never raises: the report says whether the controller
        confirmed that nothing moves (a real adapter reconnects a lost link to send it)."""
        ...

    def clear_fault(self) -> None:
        """Clear the fault so the hexapod may move again. A driver that lost its link first
        reconnects, halts and reads the motion state: it raises HexapodFaultError (and stays
        faulted) while the controller cannot be reached or still reports motion."""
        ...


@runtime_checkable
class UnsettledMover(Protocol):
    """A hexapod that can also return at the end of a move's travel, before the on-target
    wait (the platform still rings): for a look that only steers the next move, taken while
    the ringing dies down, never for a scan a verdict is judged on."""

    def move_relative_unsettled(
        self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> None:
        """As ``Hexapod.move_relative``, but returns when the travel ends, without waiting
        for the platform to settle on target (the next C-scan sees its ringing)."""
        ...


def unsettled_mover(hexapod: Hexapod) -> UnsettledMover | None:
    """``hexapod`` where it takes unsettled moves (``UnsettledMover``), else None: a move
    through the port always returns settled."""
    return hexapod if isinstance(hexapod, UnsettledMover) else None
