"""A threaded TCP server on loopback for a controller's line protocol (the GCS emulator's):
a command ends with LF (CR ignored), a control byte (below 0x20) is a command of its own that
acts at once, even inside a line; each connection is served by a thread of its own."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable

#: What a command answers (None: nothing at all).
Answer = str | None


class LineServer:
    """Serves ``on_line`` (a command line, stripped) and ``on_byte`` (a control byte); their
    answers go back encoded in ``codepage``."""

    def __init__(
        self,
        *,
        host: str,
        port: int,
        on_line: Callable[[str], Answer],
        on_byte: Callable[[int], Answer],
        codepage: str,
        name: str,
    ) -> None:
        self.host = host
        self._requested_port = port
        self._on_line, self._on_byte = on_line, on_byte
        self._codepage, self._name = codepage, name
        self._port: int | None = None
        self._running = False
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()  # guards the clients
        self._clients: set[socket.socket] = set()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int | None:
        """The bound port (None before the first ``start``)."""
        return self._port

    def start(self) -> int:
        """Listen on ``host:port`` (0: a free port) and accept; returns the bound port."""
        listener = socket.create_server((self.host, self._requested_port))
        listener.settimeout(0.1)  # so that stop() ends the accept loop promptly
        self._listener, self._port, self._running = listener, listener.getsockname()[1], True
        thread = threading.Thread(target=self._accept_loop, name=f"{self._name}-_accept_loop")
        thread.daemon = True
        thread.start()
        self._thread = thread
        return self._port

    def stop(self) -> None:
        """Close the listener and every connection; end the accept thread."""
        self._running = False
        if self._listener is not None:
            self._listener.close()
        self.drop_connections()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def drop_connections(self) -> None:
        """Close every client connection now (a pulled cable, a controller reboot)."""
        with self._lock:
            clients, self._clients = list(self._clients), set()
        for conn in clients:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while self._running:
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.1)
            with self._lock:
                self._clients.add(conn)
            thread = threading.Thread(target=self._serve, args=(conn,), name=f"{self._name}-client")
            thread.daemon = True
            thread.start()

    def _serve(self, conn: socket.socket) -> None:
        line = bytearray()
        try:
            while self._running:
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    return
                for byte in data:
                    if byte == 0x0A:
                        self._reply(conn, self._on_line(line.decode(self._codepage).strip()))
                        line.clear()
                    elif byte < 0x20 and byte != 0x0D:  # a single-byte command acts at once
                        self._reply(conn, self._on_byte(byte))
                    else:
                        line.append(byte)
        except OSError:
            return  # the connection is gone
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()

    def _reply(self, conn: socket.socket, answer: Answer) -> None:
        if answer is not None:
            conn.sendall(answer.encode(self._codepage))
