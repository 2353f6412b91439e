"""Rig clocks (the ``RigClock`` port): the wall clock of real devices and the simulated clock
that the scanner and the hexapod of one simulated rig share.

A simulated rig takes no real time to acquire or to move, so its clock counts what the real
one would have spent: each acquisition its A-scans over the line rate plus fly-back, each move
its travel plus settling, and the loop adds its own compute (a real rig waits for it too).
Each advance names its cause where it happens (``RigTimeCause``; an acquisition its pattern's
kind too), and a simulated clock keeps the account (``RigTimeLedger``): where a run's rig
time went, each part counted at its source, not inferred from the others.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Iterable, Mapping
from typing import get_args

from server.devices.interfaces import AcquisitionKind, RigClock, RigTimeCause

RIG_TIME_CAUSES: tuple[RigTimeCause, ...] = get_args(RigTimeCause)


@dataclasses.dataclass(frozen=True)
class RigTimeLedger:
    """Where a simulated rig clock's time went since its start (or, from ``since``, between
    two readings)."""

    seconds: Mapping[RigTimeCause, float]
    """Rig seconds per cause (every cause present, 0.0 where none)."""
    acquisitions: Mapping[str, tuple[int, float]]
    """Per acquisition pattern kind: how many scans and their rig seconds."""

    @property
    def total_s(self) -> float:
        return float(sum(self.seconds.values()))

    def since(self, earlier: RigTimeLedger) -> RigTimeLedger:
        """What was spent between ``earlier`` and this reading of the same clock."""
        seconds = {c: self.seconds[c] - earlier.seconds[c] for c in RIG_TIME_CAUSES}
        before = earlier.acquisitions
        acquisitions = {
            kind: (n - before.get(kind, (0, 0.0))[0], s - before.get(kind, (0, 0.0))[1])
            for kind, (n, s) in self.acquisitions.items()
            if n != before.get(kind, (0, 0.0))[0]
        }
        return RigTimeLedger(seconds=seconds, acquisitions=acquisitions)


class WallClock:
    """Real devices: time passes by itself (``time.monotonic``); ``advance`` is a no-op."""

    def now_s(self) -> float:
        return time.monotonic()

    def advance(
        self,
        seconds: float,
        *,
        cause: RigTimeCause = "idle",
        pattern: AcquisitionKind | None = None,
    ) -> None:
        _check(seconds)  # the time has already passed on a real rig


class SimulatedClock:
    """Simulated rig time: starts at ``start_s`` and moves only by ``advance``, which it
    books to the advance's cause (``ledger``). Thread-safe (a realtime hexapod's stop and the
    loop may run in different threads)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)
        self._seconds: dict[RigTimeCause, float] = dict.fromkeys(RIG_TIME_CAUSES, 0.0)
        self._acquisitions: dict[str, tuple[int, float]] = {}
        self._lock = threading.Lock()

    def now_s(self) -> float:
        with self._lock:
            return self._now_s

    def advance(
        self,
        seconds: float,
        *,
        cause: RigTimeCause = "idle",
        pattern: AcquisitionKind | None = None,
    ) -> None:
        """Move on by ``seconds`` spent on ``cause`` (an acquisition: on a ``pattern``)."""
        _check(seconds)
        if cause not in self._seconds:
            raise ValueError(f"unknown rig time cause {cause!r}; known: {RIG_TIME_CAUSES}")
        with self._lock:
            self._now_s += float(seconds)
            self._seconds[cause] += float(seconds)
            if cause == "acquisition":
                n, s = self._acquisitions.get(pattern or "full", (0, 0.0))
                self._acquisitions[pattern or "full"] = (n + 1, s + float(seconds))

    def ledger(self) -> RigTimeLedger:
        """Where the time went so far (a snapshot: ``since`` of two gives a run's share)."""
        with self._lock:
            return RigTimeLedger(seconds=dict(self._seconds), acquisitions=dict(self._acquisitions))


def rig_clock_of(devices: Iterable[object]) -> RigClock:
    """The rig clock of the first device that keeps one (a ``clock`` attribute), else the
    wall clock."""
    for device in devices:
        clock = getattr(device, "clock", None)
        if isinstance(clock, RigClock):
            return clock
    return WallClock()


def _check(seconds: float) -> None:
    if not (math.isfinite(seconds) and seconds >= 0.0):
        raise ValueError(f"a rig clock advances by a finite, non-negative time, got {seconds}")
