"""A simulated 6-DoF hexapod with a PI SpaceFAB SF-3000 BS-like profile.

Axis positions ``q = (X, Y, Z mm, U, V, W deg)`` (PI's GCS axes). The platform pose is

    T_base_platform(q) = Trans(X, Y, Z) · Trans(r) · R(U, V, W) · Trans(-r)

with ``r`` the pivot point in platform coordinates and R = Rx(U) Ry(V) Rz(W), PI's order
(U, then V, then W about the platform's moving axes), about the pivot: PI's convention, in one
place (``server.geometry.hexapod_pose``; ``T_from_q`` and ``q_from_T`` are re-exported here).
So (X, Y, Z) is the pivot's displacement from home, and home (q = 0) is the identity: at home
the platform frame coincides with the base frame.

The REPORTED pose (``q()``, ``T_base_platform()``) is the encoder value: every target is
quantised to the resolution. The TRUE pose (``true_q()``, ``true_T_base_platform()``; the
simulator's ground truth only) adds a repeatability error drawn at each arrival.

Time: a move spends its travel (the slowest axis at its top speed) plus a settling time on
the rig clock (``clock``, shared with the rig's scanner; the profile's fixed ``settle_s``
unless a ``settle`` wait is given: a simulated rig's measures its ring) and returns settled;
with ``realtime=True`` it also sleeps its travel (the clock is independent of that).

The profile (``HexapodProfile``, ``SF3000_BS``) and the record of a move that arrived
(``CompletedMove``) live in ``hexapod_profile.py``, re-exported here.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from server.devices import hexapod_checks as checks
from server.devices.clock import SimulatedClock
from server.devices.hexapod_checks import AXES
from server.devices.interfaces import (
    DeviceError,
    HaltReport,
    HexapodFaultError,
    HexapodLimits,
    RigClock,
    axis_tuple,
)
from server.devices.lifecycle import STOPPED_BY_OPERATOR, Lifecycle, LifecycleDevice
from server.devices.sim.hexapod_profile import SF3000_BS, CompletedMove, HexapodProfile
from server.geometry.hexapod_pose import T_from_q, q_from_T, vector3
from server.geometry.transforms import FloatArray

__all__ = [
    "AXES",
    "SF3000_BS",
    "STOPPED_BY_OPERATOR",
    "CompletedMove",
    "HexapodProfile",
    "SimulatedHexapod",
    "T_from_q",
    "q_from_T",
]


class SimulatedHexapod(LifecycleDevice):
    """The ``Hexapod`` Protocol in simulation: quantised targets, repeatability error, finite
    speed, faults on limits and stops (its state in a ``Lifecycle``: ``ready`` from the
    start, ``active`` while a realtime move travels). Thread-safe.

    With ``realtime=True`` a move takes its duration (it sleeps in slices of ``slice_s`` and
    a ``stop()`` from another thread halts it within one slice, at an interpolated pose);
    either way ``clock_s`` adds up the simulated travel time and the rig clock ``clock``
    (its own unless one is given: a rig shares one with its scanner) the travel and the
    settling."""

    simulated = True

    def __init__(
        self,
        *,
        profile: HexapodProfile = SF3000_BS,
        seed: int | None = 0,
        repeatability: bool = True,
        realtime: bool = False,
        slice_s: float = 0.01,
        name: str = "simulated",
        clock: RigClock | None = None,
        settle: Callable[[CompletedMove], float] | None = None,
    ) -> None:
        self.name = name
        self.clock = SimulatedClock() if clock is None else clock
        """The rig clock: each move advances it by its travel and settling time."""
        self._settle = settle
        """The settling wait of a move that arrived (the controller's on-target state); None:
        the profile's fixed ``settle_s``. A simulated rig measures it on its ringing."""
        self.profile = profile
        self.realtime = realtime
        self.slice_s = slice_s
        self._repeatable_error = repeatability
        self._rng = np.random.default_rng(seed)
        self._res = profile.resolution
        self._limits = profile.limits
        self._pivot = np.array(profile.pivot_mm, dtype=np.float64)
        self._counts = np.zeros(6, dtype=np.int64)
        """Encoder counts: the reported q is counts x resolution."""
        self._true_offset = np.zeros(6)
        """True minus reported q (repeatability error of the last arrival)."""
        self._clock_s = 0.0
        self.last_move: CompletedMove | None = None
        """The last move that arrived (rig time at the end of its travel, its start and end
        q): the simulated scanner rings after it (``sim.motion``)."""
        self._travel: _Motion | None = None
        """The realtime move in progress (a stop commits its pose at the stop's instant)."""
        self._lock = threading.Lock()  # guards the state above
        self._motion = threading.Lock()  # one move at a time
        self._life = Lifecycle(
            device="hexapod",
            not_ready="the simulated hexapod is not connected",
            ready=True,
            refuse=HexapodFaultError,
        )
        """Never disconnected: ready, active while a realtime move travels, or faulted."""

    # -- state ------------------------------------------------------------------------------
    @property
    def limits(self) -> HexapodLimits:
        return self._limits

    @property
    def pivot_mm(self) -> FloatArray:
        with self._lock:
            return self._pivot.copy()

    @property
    def clock_s(self) -> float:
        """Simulated travel time since construction (s; no settling: see ``clock``)."""
        with self._lock:
            return self._clock_s

    @property
    def moving(self) -> bool:
        """A realtime move is travelling (a stop ends it at once)."""
        with self._lock:
            return self._travel is not None

    def q(self) -> FloatArray:
        with self._lock:
            return self._counts * self._res

    def T_base_platform(self) -> FloatArray:
        with self._lock:
            return T_from_q(self._counts * self._res, pivot_mm=self._pivot)

    def pivot_in_base_mm(self) -> FloatArray:
        with self._lock:
            return self._counts[:3] * self._res[:3] + self._pivot

    def true_q(self) -> FloatArray:
        """Ground truth (simulator only): the axis positions the platform really has."""
        with self._lock:
            return self._counts * self._res + self._true_offset

    def true_T_base_platform(self) -> FloatArray:
        """Ground truth (simulator only): the platform's real pose."""
        with self._lock:
            return T_from_q(self._counts * self._res + self._true_offset, pivot_mm=self._pivot)

    # -- moves ------------------------------------------------------------------------------
    def q_after_relative(
        self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> FloatArray:
        with self._lock:
            return self._quantised(self._relative_target(translation_mm, rotation_deg)) * self._res

    def move_relative(self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike) -> None:
        with self._motion:
            with self._lock:
                target = self._relative_target(translation_mm, rotation_deg)
            self._execute(self._quantised(target))

    def move_relative_unsettled(
        self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> None:
        """``move_relative`` without the settling wait (``interfaces.UnsettledMover``): the
        clock books the travel only, and a simulated rig's next scan shows the ringing from
        the end of the travel (``sim.motion.settle_mm``)."""
        with self._motion:
            with self._lock:
                target = self._relative_target(translation_mm, rotation_deg)
            self._execute(self._quantised(target), settle=False)

    def move_twist(self, *, v_mm_s: npt.ArrayLike, omega_deg_s: npt.ArrayLike, dt_s: float) -> None:
        t, r = checks.twist_step(
            self._life, self._limits, v_mm_s=v_mm_s, omega_deg_s=omega_deg_s, dt_s=dt_s
        )
        self.move_relative(translation_mm=t, rotation_deg=r)

    def move_absolute(self, q: npt.ArrayLike) -> None:
        qa = checks.axis_values(q)
        with self._motion:
            self._execute(self._quantised(qa))

    def stop(self) -> HaltReport:
        """Halt where the platform is at this instant (a realtime move in progress is cut
        short here, not where its thread next wakes); faulted until ``clear_fault()``."""
        with self._lock:
            self._life.stop()  # the travel below ends here: no move starts after it
            motion = self._travel
            if motion is not None:
                elapsed_s = min(time.monotonic() - motion.t0_s, motion.duration_s)
                self._counts = motion.at(elapsed_s)
                self._true_offset = motion.offset
                self._clock_s += elapsed_s
                self._travel = None
                halted_elapsed_s = elapsed_s
            else:
                halted_elapsed_s = None
            q = self._counts * self._res
        if halted_elapsed_s is not None:
            # halted where it was: no target to settle on
            self.clock.advance(halted_elapsed_s, cause="move")
        return HaltReport(
            confirmed=True,
            detail="the simulated hexapod halted",
            q=axis_tuple(q),
        )

    def clear_fault(self) -> None:
        self._life.clear()

    def set_pivot(self, pivot_mm: npt.ArrayLike) -> None:
        """Move the pivot (platform coordinates). As PI's SPI command, only while U = V = W = 0,
        so that the platform does not move."""
        r = vector3(pivot_mm, "pivot_mm")
        with self._lock:
            if np.any(self._counts[3:] != 0):
                raise DeviceError("the pivot can only be changed while U = V = W = 0")
            T_true = T_from_q(self._counts * self._res + self._true_offset, pivot_mm=self._pivot)
            self._pivot = r
            self._true_offset = q_from_T(T_true, pivot_mm=r) - self._counts * self._res

    # -- internals --------------------------------------------------------------------------
    def _relative_target(
        self, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> FloatArray:
        """The relative move's axis positions from the reported pose; lock held."""
        return checks.relative_target(
            self._counts * self._res,
            translation_mm=translation_mm,
            rotation_deg=rotation_deg,
            pivot_mm=self._pivot,
        )

    def _quantised(self, q: FloatArray) -> npt.NDArray[np.int64]:
        return np.rint(q / self._res).astype(np.int64)

    def _execute(self, target: npt.NDArray[np.int64], *, settle: bool = True) -> None:
        """Move to ``target`` counts (``settle``: then wait for the platform to settle, as
        the port's moves do); call with the motion lock held. The fault check and the
        start of the motion are one step under the state lock, so a stop either comes first
        (refused) or halts the motion."""
        with self._lock:
            self._life.check()
            start = self._counts.copy()
        checks.refuse_outside_travel(self._life, target * self._res, self._limits)
        if np.array_equal(target, start):
            return  # below the resolution: nothing moves
        # The slowest axis sets the duration; all axes arrive together (linear in q).
        duration_s = self.profile.travel_s((target - start) * self._res)
        offset = (
            self._rng.uniform(-1.0, 1.0, 6) * self.profile.repeatability
            if self._repeatable_error
            else np.zeros(6)
        )
        with self._lock:
            token = self._life.begin()  # a stop since the look above: nothing moves
            motion = _Motion(start, target, offset, time.monotonic(), duration_s, token)
            if not self.realtime:
                self._counts, self._true_offset = target.copy(), offset
                self._clock_s += duration_s
                self._life.end(token)
            else:
                self._travel = motion
        if self.realtime:
            self._run_realtime(motion)
        end_s = self.clock.now_s() + duration_s
        move = CompletedMove(end_s, start * self._res, target * self._res, self._pivot)
        self.last_move = move
        self.clock.advance(duration_s, cause="move")
        if settle:
            settle_s = self.profile.settle_s if self._settle is None else self._settle(move)
            self.clock.advance(settle_s, cause="settle")  # returns settled

    def _run_realtime(self, motion: _Motion) -> None:
        """Let ``motion`` (started under the lock) take its time; a ``stop()`` meanwhile has
        committed the pose of its own instant, and this raises."""
        while (left_s := motion.t0_s + motion.duration_s - time.monotonic()) > 0.0:
            with self._lock:
                if self._travel is not motion:
                    raise HexapodFaultError(checks.INTERRUPTED)
                self._counts = motion.at(time.monotonic() - motion.t0_s)
            self._life.wait_stop(min(self.slice_s, left_s))
        with self._lock:
            if self._travel is not motion:
                raise HexapodFaultError(checks.INTERRUPTED)
            self._counts, self._true_offset = motion.target.copy(), motion.offset
            self._clock_s += motion.duration_s
            self._travel = None
            self._life.end(motion.token)


@dataclasses.dataclass(frozen=True)
class _Motion:
    """A realtime move in progress: linear in q from ``start`` to ``target`` counts."""

    start: npt.NDArray[np.int64]
    target: npt.NDArray[np.int64]
    offset: FloatArray
    """The arrival's repeatability error (true minus reported q)."""
    t0_s: float
    """Its start on the monotonic clock."""
    duration_s: float
    token: int
    """Its activity in the hexapod's lifecycle (``active`` until it arrives or stops)."""

    def at(self, elapsed_s: float) -> npt.NDArray[np.int64]:
        """The encoder counts ``elapsed_s`` after the start."""
        f = 1.0 if self.duration_s <= 0.0 else min(max(elapsed_s / self.duration_s, 0.0), 1.0)
        return np.rint(self.start + (self.target - self.start) * f).astype(np.int64)
