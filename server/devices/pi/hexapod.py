"""The ``Hexapod`` port on a PI hexapod controller (C-887 family), over PI's ``pipython``.

``pipython`` is PI's own GCS library (``pip install -e ".[pi]"``; PI's licence: we depend on
it and never copy it), imported only when a ``PiHexapod`` connects. The connection is pure
Python: a ``PISocket`` (TCP, port 50000) given to ``GCSDevice(gateway=...)``; the
``ConnectTCPIP`` path of ``GCSDevice`` needs PI's native GCS library, which Linux lacks.

Start-up (``connect()``): the first byte on a new connection is PI's stop (``#24``) and the
motion state is read (``#5``) before anything else, whatever an earlier host left the
controller doing; then ``*IDN?``, servo on for X Y Z U V W (``SVO``), reference if ``FRF?``
says the hexapod is not (``FRF``, then ``#7``/``FRF?`` until done), the pivot (``SPI``, only
while U = V = W = 0), the system velocity (``VLS``) and the travel limits (``TMN?``/``TMX?``).
Moves are ``MOV`` to a target computed with ``server.geometry.hexapod_pose`` (a relative move
of the port is a rotation about the pivot in the base frame, not a sum of axis values), then a
wait for ``ONT?`` with a timeout; ``move_axes_relative`` is ``MVR``.

Stops tell the truth (``stop()`` returns a ``HaltReport``; ``server.devices.pi.link`` carries
them). ``#24`` goes out at once, outside ``pipython``'s lock, even while another thread waits
on an answer; then the controller is asked whether anything still moves (``#5``), and only its
"no axis moving" confirms the halt.
A move's fault check and its ``MOV`` are one step under the driver's gate: a stop either comes
first (the move is refused) or after the ``MOV`` was sent (and halts it). ``halt()`` sends
``HLT`` (smooth).

A lost link (closed, or no answer within ``timeout_s``) is a fault of its own: it is kept
(``fault`` names it first) until ``clear_fault()`` succeeds, and never overwritten by a later
stop. A real C-887 finishes a commanded move when its host goes away, so the driver answers a
lost link at once: it reconnects, sends ``#24`` as its first byte and reads the motion state;
the fault then says whether the hexapod was confirmed halted, or that it may still be moving
(press the controller's own stop button). ``clear_fault()`` reconnects the same way, and
clears nothing while the controller cannot be reached or reports motion.

Errors: every GCS error becomes a ``DeviceError`` subclass carrying PI's code and message
(``code``, ``pi_message``): 7 "Position out of limits", 8 and 9 are ``HexapodLimitError`` (the
controller refused the whole command: nothing moved); 5, 10 and motion errors are
``HexapodFaultError``. As the simulator, the driver stays faulted after a refused move or a
stop until ``clear_fault()``.

Time: the device's rig clock is ``clock`` (``WallClock`` unless given, e.g. a simulated rig's
clock when the controller is the bundled emulator); timeouts always run on the wall clock.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from server.devices.clock import WallClock
from server.devices.interfaces import (
    DeviceError,
    HaltReport,
    HexapodLimitError,
    HexapodLimits,
    RigClock,
)
from server.devices.pi.gcs import PiDeviceError, PiFaultError, PiLimitError, pi_error
from server.devices.pi.link import AXES, PRESS_THE_BUTTON, PiLink
from server.geometry.hexapod_pose import T_from_q, q_after_pivot_move, twist_displacement, vector3
from server.geometry.transforms import FloatArray

if TYPE_CHECKING:
    from pipython import GCSDevice

__all__ = [
    "AXES",
    "STOPPED_BY_OPERATOR",
    "PiDeviceError",
    "PiFaultError",
    "PiHexapod",
    "PiLimitError",
]

STOPPED_BY_OPERATOR = "stopped by operator"
#: How long a stop waits for a move command in flight (so that no ``MOV`` follows the stop);
#: past it the stop goes out anyway and the move halts itself after its send.
GATE_WAIT_S = 0.2


class PiHexapod:
    """A PI hexapod behind a GCS controller on ``host:port``. Thread-safe: ``stop()`` may come
    from another thread while a move waits on target."""

    def __init__(
        self,
        *,
        host: str,
        port: int = 50000,
        timeout_s: float = 5.0,
        pivot_mm: npt.ArrayLike = (0.0, 0.0, 0.0),
        velocity_mm_s: float | None = None,
        reference: bool = True,
        clock: RigClock | None = None,
        name: str = "pi-gcs",
        poll_s: float = 0.01,
        reference_timeout_s: float = 120.0,
    ) -> None:
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        self.host, self.port, self.timeout_s = host, int(port), float(timeout_s)
        self.name = name
        self.simulated = False
        """True once connected to the bundled emulator (its ``*IDN?`` says so)."""
        self.clock: RigClock = WallClock() if clock is None else clock
        self.idn = ""
        self.velocity_mm_s = velocity_mm_s
        self.reference = reference
        self.poll_s, self.reference_timeout_s = float(poll_s), float(reference_timeout_s)
        self._requested_pivot = vector3(pivot_mm, "pivot_mm")
        self._pivot = self._requested_pivot.copy()
        self._limits: HexapodLimits | None = None
        self._fault: str | None = None
        self._lock = threading.Lock()  # guards _fault
        self._gate = threading.Lock()  # a move's fault check and its command, against a stop
        self._motion = threading.Lock()  # one move at a time
        self._stop = threading.Event()
        self._link = PiLink(
            host=host,
            port=int(port),
            timeout_s=float(timeout_s),
            poll_s=float(poll_s),
            on_refusal=self._refused,
            on_lost=self._stop.set,
        )

    @property
    def where(self) -> str:
        return self._link.where

    # -- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect (#24 and #5 first), then servo on, reference if needed, set pivot and
        velocity, read the limits; clears every fault. Raises DeviceError (PiDeviceError /
        PiFaultError with PI's code) if any step fails, or while the controller reports motion
        after the stop; then the faults are kept."""
        link = self._link
        link.drop()
        with link.io:
            device = link.open(connect_timeout_s=self.timeout_s)
            try:
                moving = link.still_moving(device)
                if moving:
                    raise pi_error(
                        PiFaultError,
                        f"the controller at {self.where} still reports motion of "
                        f"{', '.join(moving)} after its stop (#24); {PRESS_THE_BUTTON}",
                    )
                self._start_up(device)
            except Exception as exc:
                link.drop()
                raise link.translate(
                    exc, doing=f"start-up of the controller at {self.where}", recover=False
                ) from exc
        with self._lock:
            self._fault = None
        link.forget_fault()
        self._stop.clear()

    def _start_up(self, device: GCSDevice) -> None:
        self.idn = str(device.qIDN()).strip()
        self.simulated = "emulator" in self.idn.lower()
        missing = [a for a in AXES if a not in device.axes]
        if missing:
            raise pi_error(PiDeviceError, f"the controller ({self.idn}) has no axes {missing}")
        device.SVO(list(AXES), [True] * 6)
        if not all(device.qFRF(list(AXES)).values()):
            if not self.reference:
                raise pi_error(
                    PiFaultError,
                    "the hexapod is not referenced: connect with reference=True "
                    "(FRF moves it to its reference position) or reference it in PIMikroMove",
                )
            device.FRF(list(AXES))
            self._wait_referenced(device)
        pivot = device.qSPI()
        current = np.array([float(v) for v in pivot.values()][:3])
        if not np.allclose(current, self._requested_pivot, atol=1e-6):
            device.SPI(list(pivot)[:3], [float(v) for v in self._requested_pivot])
            current = np.array([float(v) for v in device.qSPI().values()][:3])
        self._pivot = current
        if self.velocity_mm_s is not None:
            device.VLS(float(self.velocity_mm_s))
        velocity = float(device.qVLS())
        q_min, q_max = device.qTMN(list(AXES)), device.qTMX(list(AXES))
        self._limits = HexapodLimits(
            q_min=tuple(float(q_min[a]) for a in AXES),  # type: ignore[arg-type]
            q_max=tuple(float(q_max[a]) for a in AXES),  # type: ignore[arg-type]
            # VLS is the system velocity: of the pivot in mm/s, of a rotation in deg/s.
            max_speed_mm_s=velocity,
            max_speed_deg_s=velocity,
        )

    def _wait_referenced(self, device: GCSDevice) -> None:
        deadline = time.monotonic() + self.reference_timeout_s
        while not (device.IsControllerReady() and all(device.qFRF(list(AXES)).values())):
            if time.monotonic() > deadline:
                raise pi_error(
                    PiFaultError,
                    f"the hexapod did not finish referencing within {self.reference_timeout_s:g} s",
                )
            time.sleep(self.poll_s)

    def close(self) -> None:
        """Close the connection (the controller keeps its state; nothing moves)."""
        self._link.drop()

    @property
    def connected(self) -> bool:
        return self._link.connected

    # -- state ------------------------------------------------------------------------------------
    @property
    def limits(self) -> HexapodLimits:
        if self._limits is None:
            raise DeviceError("the PI hexapod is not connected yet: call connect() first")
        return self._limits

    @property
    def pivot_mm(self) -> FloatArray:
        return self._pivot.copy()

    @property
    def fault(self) -> str | None:
        """Why the hexapod is faulted: a lost link first (it is kept), then what came after."""
        with self._lock:
            fault = self._fault
        parts = [p for p in (self._link.fault, fault) if p]
        return "; then ".join(parts) or None

    @property
    def link_fault(self) -> str | None:
        """The lost link and what the driver did about it (None while the link has held)."""
        return self._link.fault

    def q(self) -> FloatArray:
        pos = self._call(lambda d: d.qPOS(list(AXES)), doing="reading the position (POS?)")
        return np.array([float(pos[a]) for a in AXES])

    def T_base_platform(self) -> FloatArray:
        return T_from_q(self.q(), pivot_mm=self._pivot)

    def pivot_in_base_mm(self) -> FloatArray:
        return self.q()[:3] + self._pivot

    # -- moves ------------------------------------------------------------------------------------
    def q_after_relative(
        self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike
    ) -> FloatArray:
        return q_after_pivot_move(
            self.q(),
            translation_mm=vector3(translation_mm, "translation_mm"),
            rotation_deg=vector3(rotation_deg, "rotation_deg"),
            pivot_mm=self._pivot,
        )

    def move_relative(self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike) -> None:
        t, r = vector3(translation_mm, "translation_mm"), vector3(rotation_deg, "rotation_deg")
        with self._motion:
            self._check_ready()
            start = self.q()
            target = q_after_pivot_move(
                start, translation_mm=t, rotation_deg=r, pivot_mm=self._pivot
            )
            self._move_to(target, start=start, command="MOV")

    def move_twist(self, *, v_mm_s: npt.ArrayLike, omega_deg_s: npt.ArrayLike, dt_s: float) -> None:
        limits = self.limits
        t, r, excess = twist_displacement(
            v_mm_s=v_mm_s,
            omega_deg_s=omega_deg_s,
            dt_s=dt_s,
            max_speed_mm_s=limits.max_speed_mm_s,
            max_speed_deg_s=limits.max_speed_deg_s,
        )
        if excess is not None:
            self._refuse(excess)
        self.move_relative(translation_mm=t, rotation_deg=r)

    def move_absolute(self, q: npt.ArrayLike) -> None:
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (6,) or not np.all(np.isfinite(qa)):
            raise ValueError(f"q must be 6 finite numbers (X, Y, Z mm, U, V, W deg), got {q!r}")
        with self._motion:
            self._check_ready()
            self._move_to(qa, start=self.q(), command="MOV")

    def move_axes_relative(self, dq: npt.ArrayLike) -> None:
        """``MVR``: add ``dq`` (X, Y, Z mm, U, V, W deg) to the commanded target, axis by axis
        (a jog; unlike ``move_relative`` a rotation here is not about a base-frame axis)."""
        dqa = np.asarray(dq, dtype=np.float64)
        if dqa.shape != (6,) or not np.all(np.isfinite(dqa)):
            raise ValueError(f"dq must be 6 finite numbers, got {dq!r}")
        with self._motion:
            self._check_ready()
            start = self.q()
            self._move_to(start + dqa, start=start, command="MVR", values=dqa)

    # -- stops ------------------------------------------------------------------------------------
    def stop(self) -> HaltReport:
        """``#24``: stop all axes now, then the controller's word on motion; faulted until
        ``clear_fault()``. Never raises."""
        return self._halt(smooth=False)

    def halt(self) -> HaltReport:
        """``HLT``: halt smoothly (``#24`` when the link is busy or lost); faulted until
        ``clear_fault()`` as after ``stop()``."""
        return self._halt(smooth=True)

    def clear_fault(self) -> None:
        """Clear the fault. After a lost link: reconnect (#24 first) and start up again; on a
        live link: the controller must report no motion. Raises HexapodFaultError (PiFaultError)
        and stays faulted otherwise."""
        link = self._link
        if not link.connected:
            self.connect()  # clears the faults once it has halted and started up
            return
        try:
            with link.io:
                device = link.device
                moving = [] if device is None else link.still_moving(device)
        except Exception as exc:
            raise link.translate(exc, doing="reading the motion state (#5)") from exc
        if device is None:
            self.connect()
            return
        if moving:
            raise pi_error(
                PiFaultError,
                f"the controller reports motion of {', '.join(moving)}: the fault is not "
                f"cleared; {PRESS_THE_BUTTON}",
            )
        with self._lock:
            self._fault = None
        link.forget_fault()
        self._stop.clear()

    def _halt(self, *, smooth: bool) -> HaltReport:
        # No move command after this one: wait (briefly) for a MOV in flight to be sent.
        gated = self._gate.acquire(timeout=GATE_WAIT_S)
        try:
            self._stop.set()
            with self._lock:
                if self._fault is None:
                    self._fault = STOPPED_BY_OPERATOR
        finally:
            if gated:
                self._gate.release()
        return self._link.halt(smooth=smooth)

    # -- internals --------------------------------------------------------------------------------
    def _refused(self, words: str) -> None:
        """The controller faulted (PI's words): the first fault is the cause; a stop's own
        error 10 is not a new one."""
        with self._lock:
            if not self._stop.is_set():
                self._fault = self._fault or words

    def _call(self, fn: Any, *, doing: str) -> Any:
        return self._link.call(fn, doing=doing)

    def _check_ready(self) -> None:
        fault, connected = self.fault, self.connected
        if fault is not None:
            raise pi_error(PiFaultError, f"hexapod is faulted ({fault}); clear_fault() first")
        if not connected:
            raise pi_error(PiFaultError, "the PI hexapod is not connected: call connect() first")

    def _refuse(self, why: str, *, code: int = 0, pi_message: str = "") -> None:
        message = f"{why}; the hexapod did not move and is faulted until clear_fault()"
        with self._lock:
            self._fault = self._fault or message
        raise pi_error(PiLimitError, message, code=code, pi_message=pi_message)

    def _move_to(
        self,
        target: FloatArray,
        *,
        start: FloatArray,
        command: str,
        values: FloatArray | None = None,
    ) -> None:
        """Send MOV (or MVR ``values``) and wait until on target; motion lock held."""
        sent = target if values is None else values
        with self._gate:  # the check and the command: a stop comes before both or after both
            self._check_ready()
            try:
                self._call(
                    lambda d: getattr(d, command)(list(AXES), [float(v) for v in sent]),
                    doing=f"the move ({command})",
                )
            except HexapodLimitError as err:
                self._refuse(
                    str(err),
                    code=getattr(err, "code", 0),
                    pi_message=getattr(err, "pi_message", ""),
                )
        if self._stop.is_set():  # a stop that could not wait for the send: halt it now
            self._halt(smooth=False)
        self._wait_on_target(target, start=start)

    def _wait_on_target(self, target: FloatArray, *, start: FloatArray) -> None:
        travel_s = float(np.max(np.abs(target - start))) / max(self.limits.max_speed_mm_s, 1e-9)
        deadline = time.monotonic() + travel_s + self.timeout_s
        while True:
            if self._stop.is_set():
                raise self._interrupted()
            try:
                ont = self._call(lambda d: d.qONT(list(AXES)), doing="waiting on target (ONT?)")
            except DeviceError:
                if self._stop.is_set() and self.link_fault is None:  # the stop's own error 10
                    raise self._interrupted() from None
                raise  # a lost link says what came of it
            if all(ont.values()):
                return
            if time.monotonic() > deadline:
                report = self._halt(smooth=False)
                message = (
                    f"the hexapod was not on target within {travel_s:.2f} s of travel + "
                    f"{self.timeout_s:g} s; it was stopped ({report.detail})"
                )
                with self._lock:
                    self._fault = message
                raise pi_error(PiFaultError, message)
            time.sleep(self.poll_s)

    @staticmethod
    def _interrupted() -> PiFaultError:
        return pi_error(  # type: ignore[no-any-return]
            PiFaultError,
            f"move interrupted: {STOPPED_BY_OPERATOR}",
            code=10,
            pi_message="Controller was stopped by command",
        )
