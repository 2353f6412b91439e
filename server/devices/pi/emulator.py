"""A loopback emulator of a 6-axis PI hexapod controller (C-887-like) speaking GCS 2.0 ASCII.

It stands in for the controller when there is no hardware: the real ``pipython`` client (and so
``PiHexapod``) runs against it unmodified, in the tests and behind ``serve`` with the
``emulator`` hexapod driver. Written from the GCS protocol, not from PI's code:

- commands end with LF; an answer of several lines separates them with ``" \\n"`` (space, LF)
  and ends with a bare LF, which is how a client knows the answer is complete;
- a refused command answers nothing and leaves an error code for ``ERR?`` (which answers it and
  resets it to 0; the controller keeps only the last one): 1 syntax, 2 unknown command, 5 not
  referenced or servo off, 7 position out of limits, 9 pivot while U, V, W not all 0, 10
  stopped by command, 15 invalid axis, 17 parameter out of range, 1005 busy (referencing);
- the single-byte commands act at once, even inside a line: #5 (motion status, a hex bit mask
  of the moving axes), #7 (ready: 0xB1, busy: 0xB0), #8 (macro running: 0), #24 (stop all);
- a move takes time: every axis travels at the system velocity (``VLS``, mm/s or °/s) and the
  slowest sets the travel, then the platform settles (the profile's ``settle_s``) before
  ``ONT?`` reports on target; both are wall time multiplied by ``time_scale``;
- ``FRF`` references the whole hexapod (whatever axis it names): it travels home, then
  ``FRF?`` reports 1; before that, moves are refused with error 5.

Its physical model is a ``SimulatedHexapod`` (give the rig's, so that the rig's simulated
scanner sees what the emulator moves; give it with ``realtime=False``: the emulator keeps the
time). A move is committed to it when the travel ends (``move_absolute``, which quantises,
draws the arrival error and advances the rig clock by the travel and the settling); during the
travel ``POS?`` reports the interpolated path. A stop commits the pose reached so far.

Its words (identity, lists, answers, argument parsing) are ``emulator_protocol``; its sockets
and threads a ``line_server.LineServer``.

Test hooks: ``drop_connections()`` (the cable is pulled: the client sees the connection close)
and ``freeze()`` (the controller hangs: commands are read and never answered); ``received``
holds the commands it got, for tracing what a client sends.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from types import TracebackType

import numpy as np

from server.devices.interfaces import DeviceError, HexapodLimitError
from server.devices.pi.emulator_protocol import (
    AXES,
    CODEPAGE,
    FIXED_ANSWERS,
    PIVOT_AXES,
    GcsError,
    axis_index,
    axis_indices,
    lines,
    number,
    pairs,
    pivot_index,
)
from server.devices.pi.line_server import LineServer
from server.devices.sim.hexapod import SimulatedHexapod
from server.geometry.transforms import FloatArray


@dataclasses.dataclass(frozen=True)
class _Moment:
    """What a command sees of the motion when it arrives."""

    s: float
    """``time.monotonic()`` then."""
    settled: bool
    """No motion, or the last one ended and settled (``ONT?`` says 1)."""
    referencing: bool
    """An ``FRF`` travel is under way (moves are refused: error 1005)."""


@dataclasses.dataclass
class _Motion:
    start_q: FloatArray
    target_q: FloatArray
    t0_s: float
    travel_end_s: float
    settled_s: float
    referencing: bool = False
    committed: bool = False

    def q_at(self, now_s: float) -> FloatArray:
        span = self.travel_end_s - self.t0_s
        f = 1.0 if span <= 0.0 else min(max((now_s - self.t0_s) / span, 0.0), 1.0)
        return self.start_q + (self.target_q - self.start_q) * f


class GcsEmulator:
    """A threaded TCP server on loopback; ``start()`` returns its port. Thread-safe."""

    def __init__(
        self,
        *,
        hexapod: SimulatedHexapod | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        time_scale: float = 1.0,
        referenced: bool = False,
    ) -> None:
        if not (np.isfinite(time_scale) and time_scale >= 0.0):
            raise ValueError(f"time_scale must be a finite number >= 0, got {time_scale}")
        self.hexapod = SimulatedHexapod() if hexapod is None else hexapod
        self.host, self.time_scale = host, float(time_scale)
        profile = self.hexapod.profile
        self._max_velocity = float(min(profile.max_speed_mm_s, profile.max_speed_deg_s))
        self._velocity = self._max_velocity
        self._servo = dict.fromkeys(AXES, False)
        self._referenced = referenced
        self._error = 0
        self._motion: _Motion | None = None
        self._target_q: FloatArray = self.hexapod.q()
        self._frozen = False
        self._lock = threading.Condition()  # guards the state above; wakes the motor thread
        self._running = False
        self._server = LineServer(
            host=host,
            port=port,
            on_line=self._handle_line,
            on_byte=self._handle_byte,
            codepage=CODEPAGE,
            name="gcs-emulator",
        )
        self._motor: threading.Thread | None = None
        self.received: collections.deque[str] = collections.deque(maxlen=5000)
        """The commands received, oldest first (single bytes as ``#N``)."""

    # -- lifecycle ------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        port = self._server.port
        if port is None:
            raise RuntimeError("the emulator is not started")
        return port

    def start(self) -> int:
        """Listen on ``host:port`` (0: a free port) and serve; returns the bound port."""
        if self._running:
            return self.port
        port = self._server.start()
        self._running = True
        motor = threading.Thread(target=self._motor_loop, name="gcs-emulator-_motor_loop")
        motor.daemon = True
        motor.start()
        self._motor = motor
        return port

    def stop(self) -> None:
        """Stop serving: close the listener and every connection, end the threads."""
        with self._lock:
            self._running = False
            self._lock.notify_all()
        self._server.stop()
        if self._motor is not None:
            self._motor.join(timeout=2.0)
            self._motor = None

    def __enter__(self) -> GcsEmulator:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- test hooks -------------------------------------------------------------------------------
    def drop_connections(self) -> None:
        """Close every client connection now (a pulled cable, a controller reboot)."""
        self._server.drop_connections()

    def freeze(self, frozen: bool = True) -> None:
        """Hang (or recover): commands are read but neither executed nor answered."""
        with self._lock:
            self._frozen = frozen

    @property
    def moving(self) -> bool:
        with self._lock:
            return self._motion is not None and not self._motion.committed

    # -- the motor: commits a travel when it ends -------------------------------------------------
    def _motor_loop(self) -> None:
        with self._lock:
            while self._running:
                self._advance(time.monotonic())
                motion = self._motion
                wait_s = 0.5
                if motion is not None and not motion.committed:
                    wait_s = max(motion.travel_end_s - time.monotonic(), 0.0) + 1e-4
                self._lock.wait(wait_s)

    def _advance(self, now_s: float) -> None:
        """Commit the travel to the physical model once it has ended; lock held."""
        motion = self._motion
        if motion is None or motion.committed or now_s < motion.travel_end_s:
            return
        self._commit(motion.target_q)
        motion.committed = True
        if motion.referencing:
            self._referenced = True

    def _commit(self, q: FloatArray) -> None:
        try:
            self.hexapod.move_absolute(q)
        except HexapodLimitError:
            self._error = 7
        except DeviceError:  # the model is faulted: the motion control gives up, servo off
            self._error = 1024
            self._servo = dict.fromkeys(AXES, False)
        self._target_q = self.hexapod.q()

    def _position(self, now_s: float) -> FloatArray:
        motion = self._motion
        if motion is not None and not motion.committed:
            return motion.q_at(now_s)
        return self.hexapod.q()

    def _start_motion(self, target_q: FloatArray, *, referencing: bool = False) -> None:
        now_s = time.monotonic()
        start_q = self._position(now_s)
        per_axis_s = np.abs(target_q - start_q) / self._velocity
        travel_s = float(np.max(per_axis_s)) * self.time_scale
        settle_s = self.hexapod.profile.settle_s * self.time_scale if travel_s > 0 else 0.0
        self._motion = _Motion(
            start_q,
            target_q.copy(),
            now_s,
            now_s + travel_s,
            now_s + travel_s + settle_s,
            referencing=referencing,
        )
        self._target_q = target_q.copy()
        self._lock.notify_all()

    def _halt(self) -> None:
        """Stop where the platform is now (#24, STP, HLT); sets error 10."""
        now_s = time.monotonic()
        motion = self._motion
        if motion is not None and not motion.committed:
            self._commit(motion.q_at(now_s))
        self._motion = None
        self._target_q = self.hexapod.q()
        self._error = 10

    # -- commands ---------------------------------------------------------------------------------
    def _handle_byte(self, byte: int) -> str | None:
        self.received.append(f"#{byte}")
        with self._lock:
            if self._frozen:
                return None
            now_s = time.monotonic()
            self._advance(now_s)
            motion = self._motion
            busy = motion is not None and (now_s < motion.settled_s or not motion.committed)
            if byte == 5:
                mask = 0
                if busy and motion is not None:
                    mask = sum(1 << k for k in range(6) if motion.start_q[k] != motion.target_q[k])
                return f"{mask:X}\n"
            if byte == 7:
                referencing = motion is not None and motion.referencing and busy
                return "\xb0\n" if referencing else "\xb1\n"
            if byte == 8:
                return "0\n"
            if byte == 24:
                self._halt()
            return None

    def _handle_line(self, line: str) -> str | None:
        if not line:
            return None
        self.received.append(line)
        with self._lock:
            if self._frozen:
                return None
            self._advance(time.monotonic())
            words = line.split()
            command, args = words[0].upper(), words[1:]
            if command == "ERR?":
                code, self._error = self._error, 0
                return f"{code}\n"
            try:
                return self._dispatch(command, args)
            except GcsError as exc:
                self._error = exc.code
                return None

    def _dispatch(self, command: str, args: list[str]) -> str | None:
        """One command (lock held): its answer, None for a command that answers nothing;
        a refused one raises ``GcsError`` (its code goes to ``ERR?``)."""
        now = self._moment(time.monotonic())
        if command in FIXED_ANSWERS:
            return FIXED_ANSWERS[command]
        axis_queries = self._axis_queries(now)
        if command in axis_queries:
            ks = axis_indices(args)
            return lines([f"{AXES[k]}={axis_queries[command](k)}" for k in ks])
        handlers: dict[str, Callable[[list[str], _Moment], str | None]] = {
            "VLS?": lambda _args, _now: f"{self._velocity:.6f}\n",
            "SPI?": self._query_pivot,
            "STP": self._stop,
            "HLT": self._stop_axes,
            "SVO": self._set_servo,
            "FRF": self._reference,
            "MOV": lambda args, now: self._move(args, now, relative=False),
            "MVR": lambda args, now: self._move(args, now, relative=True),
            "VLS": self._set_velocity,
            "SPI": self._set_pivot,
        }
        if command not in handlers:
            raise GcsError(2)
        return handlers[command](args, now)

    def _moment(self, now_s: float) -> _Moment:
        motion = self._motion
        settled = motion is None or (motion.committed and now_s >= motion.settled_s)
        referencing = motion is not None and motion.referencing and not settled
        return _Moment(now_s, settled=settled, referencing=referencing)

    def _axis_queries(self, now: _Moment) -> dict[str, Callable[[int], str]]:
        """The queries answered axis by axis (``POS? X Y``: ``X=… \\n Y=…``)."""
        return {
            "POS?": lambda k: f"{self._position(now.s)[k]:.6f}",
            "MOV?": lambda k: f"{self._target_q[k]:.6f}",
            "ONT?": lambda k: "1" if now.settled else "0",
            "SVO?": lambda k: "1" if self._servo[AXES[k]] else "0",
            "FRF?": lambda k: "1" if self._referenced else "0",
            "TMN?": lambda k: f"{self.hexapod.limits.q_min[k]:.6f}",
            "TMX?": lambda k: f"{self.hexapod.limits.q_max[k]:.6f}",
            "CST?": lambda k: "HEXAPOD",
        }

    def _query_pivot(self, args: list[str], now: _Moment) -> str:
        pivot = self.hexapod.pivot_mm
        names = [a.upper() for a in args] or list(PIVOT_AXES)
        return lines([f"{n}={pivot[pivot_index(n)]:.6f}" for n in names])

    def _stop(self, args: list[str], now: _Moment) -> None:
        self._halt()

    def _stop_axes(self, args: list[str], now: _Moment) -> None:
        axis_indices(args)  # validates the axes; a hexapod halts as a whole
        self._halt()

    def _set_servo(self, args: list[str], now: _Moment) -> None:
        for name, value in pairs(args):
            k = axis_index(name)
            if value not in ("0", "1"):
                raise GcsError(1)
            self._servo[AXES[k]] = value == "1"

    def _reference(self, args: list[str], now: _Moment) -> None:
        axis_indices(args)
        if now.referencing:
            raise GcsError(1005)
        self._referenced = False
        self._start_motion(np.zeros(6), referencing=True)

    def _move(self, args: list[str], now: _Moment, *, relative: bool) -> None:
        """``MOV`` (``relative``: ``MVR``, added to the commanded target)."""
        if now.referencing:
            raise GcsError(1005)
        target = self._target_q.copy()
        for name, value in pairs(args):
            k = axis_index(name)
            target[k] = number(value) + (target[k] if relative else 0.0)
        moved = [k for k in range(6) if target[k] != self._target_q[k]] or list(range(6))
        if not self._referenced or not all(self._servo[AXES[k]] for k in moved):
            raise GcsError(5)
        lo, hi = np.asarray(self.hexapod.limits.q_min), np.asarray(self.hexapod.limits.q_max)
        if np.any(target < lo - 1e-9) or np.any(target > hi + 1e-9):
            raise GcsError(7)
        self._start_motion(target)

    def _set_velocity(self, args: list[str], now: _Moment) -> None:
        if len(args) != 1:
            raise GcsError(1)
        velocity = number(args[0])
        if not 0.0 < velocity <= self._max_velocity:
            raise GcsError(17)
        self._velocity = velocity

    def _set_pivot(self, args: list[str], now: _Moment) -> None:
        pivot = self.hexapod.pivot_mm
        for name, value in pairs(args):
            pivot[pivot_index(name)] = number(value)
        if not now.settled or np.any(self._position(now.s)[3:] != 0.0):
            raise GcsError(9)
        try:
            self.hexapod.set_pivot(pivot)
        except DeviceError:
            raise GcsError(9) from None
