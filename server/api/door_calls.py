"""The stop door's non-blocking ``accept`` and ``recv(MSG_PEEK)``, and the event loop's
``dup`` and wake-up of the door, made without letting go of the GIL (libc through
``ctypes.PyDLL``, on Linux).

Why: a call that lets go of the GIL must wait to get it back while another thread runs
Python, up to a switch interval (0.5 ms in the app: ``server.api.app.GIL_SWITCH_INTERVAL_S``).
During a burst of 1000 connections the event loop runs Python all the time; a door that
let go of the GIL at each of its 2-3 calls per connection took 0.6-0.8 s to reach the stop
at the end of the accept queue (measured). Both calls never block (a non-blocking socket,
``MSG_DONTWAIT``): holding the GIL through them costs microseconds, and the door lets go of
it once per round, in its ``select``. The event loop's thread asks the door to watch each
kept-alive connection as it goes idle (a copy of its descriptor, and a byte to wake the door):
through Python's calls that would be two waits for the GIL per response. Elsewhere (no
``accept4``): Python's own calls.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import socket
import sys
from typing import Any

__all__ = ["DoorCalls", "door_calls"]

_AGAIN = (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR)
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
_PEEK = socket.MSG_PEEK | _DONTWAIT


def _address(raw: bytes) -> tuple[str, int] | None:
    """``(host, port)`` of a Linux ``sockaddr_in`` / ``sockaddr_in6``; None for another."""
    family = int.from_bytes(raw[:2], sys.byteorder)
    port = int.from_bytes(raw[2:4], "big")
    if family == socket.AF_INET:
        return socket.inet_ntop(socket.AF_INET, raw[4:8]), port
    if family == socket.AF_INET6:
        return socket.inet_ntop(socket.AF_INET6, raw[8:24]), port
    return None


class DoorCalls:
    """``accept`` and ``peek`` on file descriptors (Python's socket module's calls)."""

    def accept(self, listener: socket.socket) -> tuple[int, Any] | None:
        """A new connection's descriptor (non-blocking) and peer; None when none waits."""
        try:
            sock, peer = listener.accept()
        except (BlockingIOError, InterruptedError):
            return None
        sock.setblocking(False)
        return sock.detach(), peer

    def peek(self, fd: int, n: int) -> bytes | None:
        """Up to ``n`` bytes that arrived on ``fd``, left there; None: none yet; b"": closed."""
        sock = socket.socket(fileno=fd)
        try:
            return sock.recv(n, _PEEK)
        except (BlockingIOError, InterruptedError):
            return None
        finally:
            sock.detach()

    def dup(self, fd: int) -> int:
        """A copy of ``fd`` (not inherited; the same socket, its flags shared)."""
        return os.dup(fd)

    def wake(self, fd: int) -> None:
        """One byte to the socket ``fd``, never blocking (a full one: the door is awake)."""
        sock = socket.socket(fileno=fd)
        try:
            with contextlib.suppress(OSError):
                sock.send(b"x", _DONTWAIT)
        finally:
            sock.detach()


class _LibcCalls(DoorCalls):
    """The same calls through libc, the GIL held (see the module docstring)."""

    def __init__(self) -> None:
        libc = ctypes.PyDLL(None, use_errno=True)
        self._accept4 = libc.accept4
        self._accept4.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._accept4.restype = ctypes.c_int
        self._recv = libc.recv
        self._recv.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        self._recv.restype = ctypes.c_ssize_t
        self._flags = socket.SOCK_NONBLOCK | socket.SOCK_CLOEXEC
        self._addr = ctypes.create_string_buffer(128)
        self._addr_len = ctypes.c_uint32()
        self._buf = ctypes.create_string_buffer(64 * 1024)
        import fcntl  # Linux's: not on every platform

        self._dupfd = fcntl.F_DUPFD_CLOEXEC
        self._fcntl = libc.fcntl
        self._fcntl.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        self._fcntl.restype = ctypes.c_int
        self._send = libc.send
        self._send.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]
        self._send.restype = ctypes.c_ssize_t

    def accept(self, listener: socket.socket) -> tuple[int, Any] | None:
        self._addr_len.value = len(self._addr)
        fd = self._accept4(listener.fileno(), self._addr, ctypes.byref(self._addr_len), self._flags)
        if fd < 0:
            code = ctypes.get_errno()
            if code in _AGAIN or code == errno.ECONNABORTED:
                return None
            raise OSError(code, f"accept: {errno.errorcode.get(code, code)}")
        return fd, _address(self._addr.raw[: self._addr_len.value])

    def peek(self, fd: int, n: int) -> bytes | None:
        got = self._recv(fd, self._buf, min(n, len(self._buf)), _PEEK)
        if got < 0:
            code = ctypes.get_errno()
            if code in _AGAIN:
                return None
            return b""  # a reset connection: the event loop sees it for itself
        return ctypes.string_at(self._buf, got)

    def dup(self, fd: int) -> int:
        got = self._fcntl(fd, self._dupfd, 0)
        if got < 0:
            code = ctypes.get_errno()
            raise OSError(code, f"dup: {errno.errorcode.get(code, code)}")
        return int(got)

    def wake(self, fd: int) -> None:
        self._send(fd, b"x", 1, _DONTWAIT)  # a full socket buffer: the door is awake already


def door_calls() -> DoorCalls:
    """The libc calls where they are (Linux), else Python's."""
    if sys.platform.startswith("linux"):
        try:
            return _LibcCalls()
        except (AttributeError, OSError):
            pass
    return DoorCalls()
