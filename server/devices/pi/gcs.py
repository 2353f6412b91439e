"""The link to a PI GCS controller over PI's ``pipython``: the TCP gateway it talks through,
and PI's error codes as driver errors carrying PI's code and message."""

from __future__ import annotations

import contextlib
import select
import socket
from collections.abc import Callable
from typing import TypeVar

from server.devices.interfaces import DeviceError, HexapodFaultError, HexapodLimitError

LIMIT_CODES = frozenset({7, 8, 9})  # position / velocity out of limits, pivot not settable
FAULT_CODES = frozenset({5, 10, 1024, -1024})  # unreferenced / servo off, stopped, motion error
COM_CODES = frozenset({-1, -2, -3, -4, -5, -6, -7, -8, -9, -10})  # pipython's interface errors
INSTALL_HINT = 'PI\'s pipython is not installed: pip install -e ".[pi]" (pipython==2.11.0.6)'


class PiErrorMixin:
    """PI's error code and message, as ``pipython`` translates them (0: not a GCS error)."""

    code: int = 0
    pi_message: str = ""


class PiDeviceError(PiErrorMixin, DeviceError):
    """The controller refused a command for another reason (syntax, parameter, busy...)."""


class PiLimitError(PiErrorMixin, HexapodLimitError):
    """The controller refused a move that would leave its workspace; nothing moved."""


class PiFaultError(PiErrorMixin, HexapodFaultError):
    """The controller (or the connection to it) is in a fault state."""


_PiError = TypeVar("_PiError", PiDeviceError, PiLimitError, PiFaultError)


def pi_error(cls: type[_PiError], message: str, *, code: int = 0, pi_message: str = "") -> _PiError:
    """An error of class ``cls`` carrying PI's ``code`` and ``pi_message``."""
    err = cls(message)
    err.code, err.pi_message = code, pi_message
    return err


def fault_error(words: str) -> PiFaultError:
    """A refused command (faulted, not connected) as ``PiFaultError`` (no PI code)."""
    return pi_error(PiFaultError, words)


def limit_error(code: int = 0, pi_message: str = "") -> Callable[[str], DeviceError]:
    """A refused move as ``PiLimitError`` carrying PI's ``code`` and ``pi_message``."""
    return lambda words: pi_error(PiLimitError, words, code=code, pi_message=pi_message)


class ConnectionLost(ConnectionError):
    """The controller closed the connection (or the socket failed)."""


#: PI's "stop all" (#24): a single byte the controller acts on at once, even inside a line or
#: while it answers another command.
STOP_ALL = b"\x18"


def socket_class() -> type:
    """A ``PISocket`` that waits for data with ``select`` (``pipython``'s reader polls its
    non-blocking socket in a tight loop, a whole core while it waits) and reports a closed
    connection at once instead of after ``pipython``'s timeout; its connect has a timeout.
    ``halt_first``: its first byte on the wire is PI's stop (#24), before anything else;
    ``send_stop()`` sends that byte now, outside ``pipython``'s lock (so a stop never waits
    behind a query in flight)."""
    try:
        from pipython.pidevice.interfaces.pigateway import PI_CONTROLLER_CODEPAGE
        from pipython.pidevice.interfaces.pisocket import PISocket
    except ImportError as exc:
        raise DeviceError(INSTALL_HINT) from exc

    class WaitingPISocket(PISocket):
        WAIT_S = 0.02
        _socket: socket.socket | None  # PISocket's own: None until it connects

        def __init__(
            self, host: str, port: int, *, connect_timeout_s: float, halt_first: bool = False
        ) -> None:
            self._connect_timeout_s = connect_timeout_s
            super().__init__(host=host, port=port, autoconnect=False)
            self.ConnectTCPIP(host, port)
            if halt_first:
                self.send_stop()

        def send_stop(self) -> None:
            """#24 now (raises ConnectionLost when the link is gone)."""
            sock = self._socket
            if sock is None or not self._connected:
                raise ConnectionLost("the connection to the controller is closed")
            try:
                if sock.send(STOP_ALL) != 1:
                    raise ConnectionLost("the stop byte could not be sent")
            except OSError as exc:
                raise ConnectionLost(f"sending the stop failed: {exc}") from exc

        def ConnectTCPIP(self, ipaddress: str, ipport: int = 50000) -> None:
            self._host, self._port = ipaddress, ipport
            sock = socket.create_connection((ipaddress, ipport), timeout=self._connect_timeout_s)
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._socket, self._connected = sock, True
            # No connection-status callbacks: pipython keeps them in one class-wide list, and
            # calling them would make every other live GCSDevice query its own controller.

        def read(self) -> str:
            sock = self._socket
            if sock is None or not self._connected:
                raise ConnectionLost("the connection to the controller is closed")
            try:
                readable, _, _ = select.select([sock], [], [], self.WAIT_S)
                if not readable:
                    return ""
                data = sock.recv(2048)
            except BlockingIOError:
                return ""
            except (OSError, ValueError) as exc:
                raise ConnectionLost(f"the connection to the controller failed: {exc}") from exc
            if not data:
                raise ConnectionLost("the controller closed the connection")
            return str(data.decode(PI_CONTROLLER_CODEPAGE, errors="ignore"))

        def send(self, msg: str) -> None:
            if self._socket is None or not self._connected:
                raise ConnectionLost("the connection to the controller is closed")
            try:
                super().send(msg)
            except OSError as exc:
                raise ConnectionLost(f"sending to the controller failed: {exc}") from exc

        def close(self) -> None:
            if self._socket is None or not self._connected:
                return
            self._connected = False
            with contextlib.suppress(OSError):  # already reset by the peer
                self._socket.shutdown(socket.SHUT_RDWR)
            self._socket.close()

    return WaitingPISocket
