"""The link to one PI GCS controller: a connection whose first byte is PI's stop, PI's
``pipython`` over it one exchange at a time, the stop byte outside that, and the lost link
kept as a fault of its own (``PiHexapod`` drives the moves over it).

The link's state is the driver's ``Lifecycle`` (``server.devices.lifecycle``): opening and
dropping the connection link and unlink it there, and a lost link is kept there as a fault
of its own (``Lifecycle.lose_link``), named first.

A stop never waits behind a query in flight: ``#24`` is one byte the controller acts on at
once, written straight to the socket. The halt is then confirmed by the controller's own
answer that no axis moves (``#5``, then ``POS?``), within ``CONFIRM_S``.

A lost link (closed, or no answer within the link's timeout) is answered at once
(``recover``): reconnect, ``#24`` as the first byte, read the motion state. A real C-887
finishes a commanded move when its host goes away, so the kept words say whether the halt
was confirmed or that the hexapod may still be moving (press the controller's stop button).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from server.devices.interfaces import DeviceError, HaltReport, axis_tuple
from server.devices.lifecycle import Lifecycle
from server.devices.pi.gcs import (
    COM_CODES,
    FAULT_CODES,
    INSTALL_HINT,
    LIMIT_CODES,
    ConnectionLost,
    PiDeviceError,
    PiFaultError,
    PiLimitError,
    pi_error,
    socket_class,
)

if TYPE_CHECKING:
    from pipython import GCSDevice

AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
#: How long a stop waits for the controller's word that nothing moves before it reports the
#: halt unconfirmed (a C-887 answers #5 within milliseconds; #24 stops it at once).
CONFIRM_S = 1.0
#: How long a smooth halt (HLT) waits for an exchange in flight before it sends #24 instead.
HLT_WAIT_S = 0.2
#: A stop or a lost link reconnects within this (then sends #24 before anything else).
RECONNECT_S = 1.0
PRESS_THE_BUTTON = (
    "the hexapod may still be moving: press the controller's own stop button (or switch it "
    "off), then check its cable and network"
)


class PiLink:
    """The connection to the controller at ``host:port``, its state kept in ``life`` (the
    driver's lifecycle). Thread-safe."""

    def __init__(
        self,
        *,
        host: str,
        port: int,
        timeout_s: float,
        poll_s: float,
        life: Lifecycle,
        on_refusal: Callable[[str], None],
    ) -> None:
        self.host, self.port, self.timeout_s, self.poll_s = host, int(port), timeout_s, poll_s
        self._life = life
        self._on_refusal = on_refusal
        """Called with PI's words when the controller faults (error 5, 10, motion errors)."""
        self.io = threading.RLock()
        """One exchange with the controller at a time (held across a start-up's steps)."""
        self._lock = threading.Lock()  # guards _device, _gateway
        self._device: GCSDevice | None = None
        self._gateway: Any = None

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        with self._lock:
            return self._device is not None

    @property
    def device(self) -> GCSDevice | None:
        with self._lock:
            return self._device

    @property
    def fault(self) -> str | None:
        """The lost link and what came of the last attempt to reach the controller, since
        when; None while the link has held (or since the fault was cleared)."""
        return self._life.link_fault

    def note(self, words: str) -> None:
        """Keep the lost link as the fault (``Lifecycle.lose_link``)."""
        self._life.lose_link(words)

    # -- connection -------------------------------------------------------------------------------
    def open(self, *, connect_timeout_s: float) -> GCSDevice:
        """A new connection whose first byte is #24, kept as the device. Hold ``io``."""
        try:
            from pipython import GCSDevice
        except ImportError as exc:
            raise DeviceError(INSTALL_HINT) from exc
        self.drop()
        try:
            gateway = socket_class()(
                self.host, self.port, connect_timeout_s=connect_timeout_s, halt_first=True
            )
        except (OSError, ConnectionLost) as exc:
            raise pi_error(
                PiFaultError,
                f"cannot connect to the PI controller at {self.where} ({exc}); check that it "
                "is on, reachable, and that no other program holds its connection",
            ) from exc
        gateway.settimeout(int(self.timeout_s * 1000))
        try:
            device = GCSDevice(gateway=gateway)
        except Exception:
            with contextlib.suppress(Exception):
                gateway.close()
            raise
        with self._lock:
            self._device, self._gateway = device, gateway
            self._life.linked()
        return device

    def drop(self) -> None:
        """Close the connection (the controller keeps its state; nothing moves)."""
        with self._lock:
            device, self._device, self._gateway = self._device, None, None
            self._life.unlinked()
        if device is None:
            return
        # A broken connection may fail to close: it is gone either way.
        with contextlib.suppress(Exception):
            device.__exit__(None, None, None)  # unregisters pipython's callback, closes

    def still_moving(self, device: GCSDevice) -> list[str]:
        """The axes the controller reports moving (#5) until none or ``CONFIRM_S``; first
        clears the error a stop leaves (10), so the next command is not refused by it."""
        device.qERR()
        deadline = time.monotonic() + CONFIRM_S
        while True:
            moving = [a for a, m in device.IsMoving(list(AXES)).items() if m]
            if not moving or time.monotonic() > deadline:
                return moving
            time.sleep(self.poll_s)

    def call(self, fn: Any, *, doing: str) -> Any:
        """Run one pipython call; a GCS or connection error becomes a driver error (and a lost
        connection a fault of its own, answered by a reconnect and a stop)."""
        with self.io:
            device = self.device
            if device is None:
                fault = self.fault
                raise pi_error(
                    PiFaultError,
                    "the PI hexapod is not connected"
                    + (f" ({fault})" if fault else "")
                    + ": clear_fault() reconnects",
                )
            try:
                return fn(device)
            except Exception as exc:
                raise self.translate(exc, doing=doing) from exc

    def translate(self, exc: BaseException, *, doing: str, recover: bool = True) -> DeviceError:
        """The driver error for a pipython / socket error, recording faults; a lost link is
        answered by a reconnect and a stop (``recover``)."""
        if isinstance(exc, DeviceError):
            return exc
        code = getattr(exc, "val", None)
        if isinstance(exc, (ConnectionLost, OSError)) or (
            isinstance(code, int) and code in COM_CODES
        ):
            why = (
                f"no answer within {self.timeout_s:g} s (PI error {code})"
                if isinstance(code, int)
                else str(exc)
            )
            message = (
                f"lost the connection to the PI controller at {self.where} during {doing}: {why}"
            )
            self.drop()
            if recover:
                message = self.recover(message)
            return pi_error(PiFaultError, message, code=code if isinstance(code, int) else 0)
        if isinstance(code, int):
            from pipython import GCSError

            pi_message = str(GCSError.translate_error(code)).removesuffix(f" {code}")
            message = f"the PI controller refused {doing}: error {code}, {pi_message!r}"
            if code in LIMIT_CODES:
                return pi_error(PiLimitError, message, code=code, pi_message=pi_message)
            if code in FAULT_CODES:
                self._on_refusal(message)
                return pi_error(PiFaultError, message, code=code, pi_message=pi_message)
            return pi_error(PiDeviceError, message, code=code, pi_message=pi_message)
        return pi_error(PiDeviceError, f"the PI driver failed during {doing}: {exc}")

    # -- stops ------------------------------------------------------------------------------------
    def send_stop(self) -> bool:
        """#24 over the live link now; whether it went out."""
        with self._lock:
            gateway = self._gateway
        if gateway is None:
            return False
        try:
            gateway.send_stop()
        except (ConnectionLost, OSError):
            return False
        return True

    def send_hlt(self) -> bool:
        """HLT (a smooth halt) when the link is free within ``HLT_WAIT_S``; whether it went."""
        if not self.io.acquire(timeout=HLT_WAIT_S):
            return False
        try:
            device = self.device
            if device is None:
                return False
            device.HLT(list(AXES), noraise=True)
            return True
        except Exception:
            return False
        finally:
            self.io.release()

    def halt(self, *, smooth: bool) -> HaltReport:
        """A stop (HLT when ``smooth``, else #24) that reaches the controller, over a new
        connection if need be, and the controller's word on it."""
        sent = self.send_hlt() if smooth else self.send_stop()
        if not sent:
            why = self.reach_with_a_stop(why="a stop found the link to it lost")
            if why is not None:
                return HaltReport(confirmed=False, detail=why)
        report = self.confirm_halt()
        if not report.confirmed and not self.connected:  # the link broke under the stop
            why = self.reach_with_a_stop(why=report.detail)
            if why is not None:
                return HaltReport(confirmed=False, detail=why)
            report = self.confirm_halt()
        return report

    def reach_with_a_stop(self, *, why: str) -> str | None:
        """#24 over a live link, else over a new connection; None once sent, else why not
        (the link fault then says so too)."""
        if not self.io.acquire(timeout=RECONNECT_S + CONFIRM_S):
            return (
                f"the stop could not be sent to the PI controller at {self.where}: its link is "
                f"busy and does not answer; {PRESS_THE_BUTTON}"
            )
        try:
            if self.send_stop():  # another thread reconnected meanwhile
                return None
            try:
                self.open(connect_timeout_s=RECONNECT_S)  # its first byte is #24
            except Exception as exc:
                self.drop()
                words = (
                    f"{why}, and the stop could not reach the PI controller at {self.where} "
                    f"({exc}); {PRESS_THE_BUTTON}"
                )
                self.note(words)
                return words
            return None
        finally:
            self.io.release()

    def confirm_halt(self) -> HaltReport:
        """The controller's word that nothing moves after a stop (#5, then POS?)."""
        if not self.io.acquire(timeout=CONFIRM_S):
            return HaltReport(
                confirmed=False,
                detail=(
                    f"the stop (#24) was sent, but the controller at {self.where} did not "
                    f"answer within {CONFIRM_S:g} s whether it halted; {PRESS_THE_BUTTON}"
                ),
            )
        try:
            return self._confirm_halt()
        finally:
            self.io.release()

    def _confirm_halt(self) -> HaltReport:
        with self._lock:
            device, gateway = self._device, self._gateway
        if device is None:
            return HaltReport(
                confirmed=False, detail=f"the link was lost after the stop; {PRESS_THE_BUTTON}"
            )
        try:  # a stop's answer is due within CONFIRM_S, not the link's timeout
            gateway.settimeout(int(min(CONFIRM_S, self.timeout_s) * 1000))
            moving = self.still_moving(device)
            pos = None if moving else device.qPOS(list(AXES))
        except Exception as exc:
            err = self.translate(exc, doing="confirming the halt (#5)", recover=False)
            self.drop()
            self.note(str(err))
            return HaltReport(confirmed=False, detail=f"{err}; {PRESS_THE_BUTTON}")
        finally:
            with contextlib.suppress(Exception):
                gateway.settimeout(int(self.timeout_s * 1000))
        if moving:
            return HaltReport(
                confirmed=False,
                detail=(
                    f"the controller still reports motion of {', '.join(moving)} "
                    f"{CONFIRM_S:g} s after its stop (#24); {PRESS_THE_BUTTON}"
                ),
            )
        assert pos is not None  # read once nothing moved
        q = axis_tuple(pos[a] for a in AXES)
        where = ", ".join(f"{a} {v:.4f}" for a, v in zip(AXES, q, strict=True))
        return HaltReport(
            confirmed=True,
            detail=f"the controller reports no axis moving after its stop; halted at {where}",
            q=q,
        )

    def recover(self, lost: str) -> str:
        """After a lost link: reconnect with #24 first and ask for motion; the fault (kept)
        and the returned words say what came of it."""
        self._life.interrupt()  # no move goes on from here without an operator
        why = self.reach_with_a_stop(why=lost)
        if why is not None:
            return why  # noted as the link fault
        report = self.confirm_halt()
        if report.confirmed:
            words = f"{lost}; reconnected and halted it ({report.detail}); clear_fault() to go on"
        else:
            words = f"{lost}; reconnected, but {report.detail}"
        self.note(words)
        return words
