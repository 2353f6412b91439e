"""The ``Hexapod`` port on a PI hexapod controller (C-887 family), over PI's ``pipython``.

``pipython`` is PI's own GCS library (``pip install -e ".[pi]"``; PI's licence: we depend on
it and never copy it), imported only when a ``PiHexapod`` connects. The connection is pure
Python: a ``PISocket`` (TCP, port 50000) given to ``GCSDevice(gateway=...)``; the
``ConnectTCPIP`` path of ``GCSDevice`` needs PI's native GCS library, which Linux lacks.

Start-up (``connect()``): the first byte on a new connection is PI's stop (``#24``) and the
motion state is read (``#5``) before anything else, whatever an earlier host left the
controller doing; then ``*IDN?``, servo on for X Y Z U V W (``SVO``), reference if ``FRF?``
says the hexapod is not (``FRF``, then ``#7``/``FRF?`` until done), the pivot (``SPI``, only
while U = V = W = 0), the system velocity (``VLS``) and the travel limits (``TMN?``/``TMX?``)
(those steps: ``startup.py``).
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

State: one ``Lifecycle`` (``server.devices.lifecycle``) for the driver and its link:
``disconnected`` until ``connect()``, ``connected`` during the start-up, then ``ready``,
``active`` from a ``MOV`` until on target, ``faulted`` until ``clear_fault()``. The move
checks (and their words) are the simulator's: ``server.devices.hexapod_checks``.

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

from server.devices import hexapod_checks as checks
from server.devices.clock import WallClock
from server.devices.interfaces import (
    DeviceError,
    HaltReport,
    HexapodLimitError,
    HexapodLimits,
    RigClock,
)
from server.devices.lifecycle import STOPPED_BY_OPERATOR, Lifecycle, LifecycleDevice
from server.devices.pi import startup
from server.devices.pi.gcs import (
    PiDeviceError,
    PiFaultError,
    PiLimitError,
    fault_error,
    limit_error,
    pi_error,
)
from server.devices.pi.link import AXES, PRESS_THE_BUTTON, PiLink
from server.geometry.hexapod_pose import T_from_q, vector3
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

#: How long a stop waits for a move command in flight (so that no ``MOV`` follows the stop);
#: past it the stop goes out anyway and the move halts itself after its send.
GATE_WAIT_S = 0.2


class PiHexapod(LifecycleDevice):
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
        self._life = Lifecycle(
            device="hexapod",
            not_ready="the PI hexapod is not connected: call connect() first",
            refuse=fault_error,
        )
        self._gate = threading.Lock()  # a move's fault check and its command, against a stop
        self._motion = threading.Lock()  # one move at a time
        self._link = PiLink(
            host=host,
            port=int(port),
            timeout_s=float(timeout_s),
            poll_s=float(poll_s),
            life=self._life,
            on_refusal=self._refused,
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
            self._life.configuring()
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
            self._life.configured()  # ready, every fault cleared

    def _start_up(self, device: GCSDevice) -> None:
        """The start-up's steps (``startup.py``), each one's result kept as it comes."""
        self.idn = str(device.qIDN()).strip()
        self.simulated = "emulator" in self.idn.lower()
        startup.check_axes(device, idn=self.idn)
        startup.servo_on_and_reference(
            device,
            reference=self.reference,
            poll_s=self.poll_s,
            timeout_s=self.reference_timeout_s,
        )
        self._pivot = startup.set_pivot(device, self._requested_pivot)
        self._limits = startup.read_limits(device, velocity_mm_s=self.velocity_mm_s)

    def close(self) -> None:
        """Close the connection (the controller keeps its state; nothing moves)."""
        self._link.drop()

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
    def link_fault(self) -> str | None:
        """The lost link and what the driver did about it (None while the link has held);
        ``fault`` names it first, then what came after."""
        return self._life.link_fault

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
        return checks.relative_target(
            self.q(), translation_mm=translation_mm, rotation_deg=rotation_deg, pivot_mm=self._pivot
        )

    def move_relative(self, *, translation_mm: npt.ArrayLike, rotation_deg: npt.ArrayLike) -> None:
        t, r = vector3(translation_mm, "translation_mm"), vector3(rotation_deg, "rotation_deg")
        with self._motion:
            self._life.check()
            start = self.q()
            target = checks.relative_target(
                start, translation_mm=t, rotation_deg=r, pivot_mm=self._pivot
            )
            self._move_to(target, start=start, command="MOV")

    def move_twist(self, *, v_mm_s: npt.ArrayLike, omega_deg_s: npt.ArrayLike, dt_s: float) -> None:
        t, r = checks.twist_step(
            self._life,
            self.limits,
            v_mm_s=v_mm_s,
            omega_deg_s=omega_deg_s,
            dt_s=dt_s,
            error=limit_error(),
        )
        self.move_relative(translation_mm=t, rotation_deg=r)

    def move_absolute(self, q: npt.ArrayLike) -> None:
        qa = checks.axis_values(q)
        with self._motion:
            self._life.check()
            self._move_to(qa, start=self.q(), command="MOV")

    def move_axes_relative(self, dq: npt.ArrayLike) -> None:
        """``MVR``: add ``dq`` (X, Y, Z mm, U, V, W deg) to the commanded target, axis by axis
        (a jog; unlike ``move_relative`` a rotation here is not about a base-frame axis)."""
        dqa = checks.axis_values(dq, "dq")
        with self._motion:
            self._life.check()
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
        self._life.clear()

    def _halt(self, *, smooth: bool) -> HaltReport:
        # No move command after this one: wait (briefly) for a MOV in flight to be sent.
        gated = self._gate.acquire(timeout=GATE_WAIT_S)
        try:
            self._life.stop()  # no move begins after this, none is active from here
        finally:
            if gated:
                self._gate.release()
        return self._link.halt(smooth=smooth)

    # -- internals --------------------------------------------------------------------------------
    def _refused(self, words: str) -> None:
        """The controller faulted (PI's words): the first fault is the cause; a stop's own
        error 10 is not a new one."""
        if not self._life.stop_requested:
            self._life.fail(words)

    def _call(self, fn: Any, *, doing: str) -> Any:
        return self._link.call(fn, doing=doing)

    def _move_to(
        self,
        target: FloatArray,
        *,
        start: FloatArray,
        command: str,
        values: FloatArray | None = None,
    ) -> None:
        """Send MOV (or MVR ``values``) and wait until on target (``active`` meanwhile);
        motion lock held."""
        sent = target if values is None else values
        with self._gate:  # the check and the command: a stop comes before both or after both
            token = self._life.begin()
            try:
                self._send(command, sent)
            except BaseException:
                self._life.end(token)
                raise
        try:
            if self._life.stop_requested:  # a stop that could not wait for the send: halt it
                self._halt(smooth=False)
            self._wait_on_target(target, start=start)
        finally:
            self._life.end(token)

    def _send(self, command: str, values: FloatArray) -> None:
        """``MOV`` / ``MVR``; PI's refusal (error 7, 8 or 9: nothing moved) faults and is
        worded as the simulator's (``hexapod_checks.refuse``), with PI's code."""
        try:
            self._call(
                lambda d: getattr(d, command)(list(AXES), [float(v) for v in values]),
                doing=f"the move ({command})",
            )
        except HexapodLimitError as err:
            error = limit_error(getattr(err, "code", 0), getattr(err, "pi_message", ""))
            checks.refuse(self._life, str(err), error=error)

    def _wait_on_target(self, target: FloatArray, *, start: FloatArray) -> None:
        travel_s = float(np.max(np.abs(target - start))) / max(self.limits.max_speed_mm_s, 1e-9)
        deadline = time.monotonic() + travel_s + self.timeout_s
        while True:
            if self._life.stop_requested:
                raise self._interrupted()
            try:
                ont = self._call(lambda d: d.qONT(list(AXES)), doing="waiting on target (ONT?)")
            except DeviceError:
                if self._life.stop_requested and self.link_fault is None:  # the stop's own error 10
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
                self._life.fail(message, replace=True)  # the cause, not the stop it needed
                raise pi_error(PiFaultError, message)
            time.sleep(self.poll_s)

    @staticmethod
    def _interrupted() -> PiFaultError:
        return pi_error(
            PiFaultError,
            checks.INTERRUPTED,
            code=10,
            pi_message="Controller was stopped by command",
        )
