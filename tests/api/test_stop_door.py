"""The stop door (issue 27, ``server/api/stop_door.py``): its first look at a connection's
bytes against h11 and ``in_stop_lane`` (its oracle), its libc calls against Python's, and
``DoorServer`` on a real port with a toy app: which requests the door answers (on its own
thread) and which it hands to the event loop untouched. The latency under a flood is
``tests/faults/test_faults_flood.py``'s (a real ``serve``)."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import socket
import threading
import time
from types import SimpleNamespace
from typing import Any

import h11
import pytest
import uvicorn
from kits.faults_kit import wait_for

from server.api.connections import ConnectionLimits, bounded_h11
from server.api.door_calls import DoorCalls, door_calls
from server.api.door_server import DoorServer
from server.api.inflight import in_stop_lane
from server.api.stop_answer import answer_stop, stop_scope
from server.api.stop_triage import could_stop, triage
from server.store.models import TokenRole

HEADS = [
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\n\r\n",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\ncontent-length:  00\r\n\r\n",
    b"POST /api/v1/robot/stop?x=1 HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer t\r\n\r\n",
    b"POST /api/v1/jobs/12/stop HTTP/1.0\r\nHost: x\r\n\r\n",
    b"POST /api/v1/jobs/12/stop HTTP/1.1\nHost: x\n\n",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nContent-Length: 64\r\n\r\n{",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nContent-Length: 010\r\n\r\n",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n",
    b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nX-Content-Length: 5\r\n\r\n",
    b"POST /api/v1/robot/stopx HTTP/1.1\r\nHost: x\r\n\r\n",
    b"POST /api/v1/jobs/1x/stop HTTP/1.1\r\nHost: x\r\n\r\n",
    b"POST /api/v1/robot/stop/../x HTTP/1.1\r\nHost: x\r\n\r\n",
    b"GET /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\n\r\n",
    b"POST /api/v1/patients HTTP/1.1\r\nHost: x\r\n\r\n",
]


def _oracle(data: bytes) -> bool:
    """A complete head h11 reads as a stop lane's request (what the door may answer)."""
    conn = h11.Connection(h11.SERVER)
    conn.receive_data(data)
    event = conn.next_event()
    return isinstance(event, h11.Request) and stop_scope(event, peer=None) is not None


@pytest.mark.parametrize("head", HEADS)
def test_the_first_look_never_turns_away_what_h11_reads_as_a_stop(head: bytes) -> None:
    stop = _oracle(head)
    if stop:
        assert could_stop(head), head
    verdict = triage(head, admits=lambda scope: True, peer=("10.0.0.1", 5))
    assert verdict[0] == ("stop" if stop else "pass"), (head, verdict[:1])
    if stop:
        scope = verdict[1]
        assert scope is not None and in_stop_lane(scope) and scope["client"] == ("10.0.0.1", 5)
        assert verdict[3] == len(head)  # the whole head is taken off the socket, no more


def test_triage_waits_for_a_stops_head_and_asks_about_its_token() -> None:
    head = HEADS[3]
    for cut in (4, 13, 30, len(head) - 1):
        assert triage(head[:cut], admits=lambda scope: True, peer=None)[0] == "wait", cut
    assert triage(head, admits=lambda scope: False, peer=None)[0] == "pass"
    assert triage(b"GET / HTTP/1.1\r\n", admits=lambda scope: True, peer=None)[0] == "pass"
    bad = b"POST /api/v1/robot/stop HTTP/9\r\n\r\n"
    assert triage(bad, admits=lambda scope: True, peer=None)[0] == "pass"


def test_the_libc_calls_give_what_pythons_give() -> None:
    fast, plain = door_calls(), DoorCalls()
    with socket.create_server(("127.0.0.1", 0)) as listener:
        listener.setblocking(False)
        for calls in (fast, plain):
            assert calls.accept(listener) is None  # nothing waits
            client = socket.create_connection(listener.getsockname())
            got = None
            while got is None:
                got = calls.accept(listener)
            fd, peer = got
            assert peer == client.getsockname()
            assert calls.peek(fd, 100) is None  # nothing sent yet
            client.sendall(b"POST /api/v1/robot/stop")
            data = None
            while not data:
                data = calls.peek(fd, 100)
            assert data == b"POST /api/v1/robot/stop"
            assert calls.peek(fd, 4) == b"POST"  # peeked: still there
            copy = calls.dup(fd)  # the same socket: its bytes, peeked through either
            assert copy != fd and calls.peek(copy, 100) == b"POST /api/v1/robot/stop"
            os.close(copy)
            ours, theirs = socket.socketpair()
            ours.setblocking(False)
            calls.wake(ours.fileno())
            assert theirs.recv(10) == b"x"
            ours.close()
            theirs.close()
            client.close()
            time.sleep(0.05)
            assert calls.peek(fd, 100) == b"POST /api/v1/robot/stop"  # then its end
            socket.socket(fileno=fd).close()


@dataclasses.dataclass(frozen=True)
class _Principal:
    role: TokenRole


class _Tokens:
    def get(self, secret: str) -> _Principal | None:
        return {"op": _Principal(TokenRole.OPERATOR), "lims": _Principal(TokenRole.LIMS)}.get(
            secret
        )


def _exchange(port: int, request: bytes, *, then: bytes = b"", between: Any = None) -> list[bytes]:
    """The answers to ``request`` (and ``then``, on the same connection, after ``between()``
    if given), each whole."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        out = []
        for i, r in enumerate((request, then) if then else (request,)):
            if i == 1 and between is not None:
                between()
            s.sendall(r)
            got = b""
            while b"\r\n\r\n" not in got or not got.endswith(b"ok"):
                chunk = s.recv(4096)
                if not chunk:
                    break
                got += chunk
            out.append(got)
        return out


def test_the_door_answers_the_stop_lane_on_its_thread_and_hands_the_rest_over() -> None:
    ran: list[tuple[str, str]] = []
    loops: dict[str, asyncio.AbstractEventLoop] = {}

    async def app(scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return
        ran.append((scope["path"], threading.current_thread().name))
        loops[threading.current_thread().name] = asyncio.get_running_loop()
        await receive()
        head = [(b"content-length", b"2"), (b"x-app", b"yes")]
        await send({"type": "http.response.start", "status": 200, "headers": head})
        await send({"type": "http.response.body", "body": b"ok"})

    protocol = bounded_h11(ConnectionLimits(head_timeout_s=5))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = uvicorn.Config(app, port=port, http=protocol, lifespan="off", log_level="warning")
    fake = SimpleNamespace(state=SimpleNamespace(ctx=SimpleNamespace(tokens=_Tokens())))
    server = DoorServer(config, app=fake)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for("the server", lambda: server.started, timeout_s=10)
    stop = b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer op\r\n\r\n"
    job_stop = b"POST /api/v1/jobs/3/stop HTTP/1.1\r\nHost: x\r\nCookie: octservo_token=lims"
    job_stop += b"\r\n\r\n"
    try:
        (answer,) = _exchange(port, stop)
        assert answer.startswith(b"HTTP/1.1 200 ") and b"x-app: yes" in answer
        assert b"connection: close" in answer.lower() and b"date: " in answer.lower()
        assert _exchange(port, job_stop)[0].startswith(b"HTTP/1.1 200 ")
        # the event loop's: another route, a stop with a body, a token that may not stop, a
        # request on a kept-alive connection (the door watched it, then let it be)
        get = b"GET /api/v1/devices HTTP/1.1\r\nHost: x\r\n\r\n"
        assert _exchange(port, get)[0].startswith(b"HTTP/1.1 200 ")
        body = b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n{}"
        _exchange(port, body)
        _exchange(port, stop.replace(b"Bearer op", b"Bearer lims"))
        door = server.door
        assert door is not None

        def watched() -> None:
            wait_for("the door to watch it", lambda: door._watched, timeout_s=10)

        first, second = _exchange(port, get, then=get, between=watched)
        assert first.startswith(b"HTTP/1.1 200 ") and second.startswith(b"HTTP/1.1 200 ")
        assert door.answered == 2

        # a stop on a kept-alive connection (a console's, a LIMS's pool): the door's, even
        # while the event loop is busy
        def busy_loop() -> None:
            watched()
            loops[thread.name].call_soon_threadsafe(time.sleep, 0.5)

        # (the loop, woken by its read, may still read it first: then it answers it)
        tries = 0
        while door.answered == 2 and tries < 5:
            tries += 1
            first, second = _exchange(port, get, then=stop, between=busy_loop)
            assert first.startswith(b"HTTP/1.1 200 ") and second.startswith(b"HTTP/1.1 200 ")
        assert b"connection: close" in second.lower() and door.answered == 3
        at_door = [path for path, name in ran if name == "octservo-stop-loop"]
        assert at_door == ["/api/v1/robot/stop", "/api/v1/jobs/3/stop", "/api/v1/robot/stop"]
        assert len(ran) == 7 + 2 * tries, ran
        # a watched connection the event loop closes is closed (the door's copy with it)
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(get)
            watched()

            def close_all() -> None:
                for protocol_conn in list(protocol.registry.where):
                    protocol_conn.transport.close()

            loops[thread.name].call_soon_threadsafe(close_all)
            got = b""
            while chunk := s.recv(4096):
                got += chunk
            assert got.startswith(b"HTTP/1.1 200 ")  # then its end: closed
        wait_for("the door to let it go", lambda: not door._watched, timeout_s=10)
        # a connection that sends nothing is handed over after LOOK_S, its deadline there
        with socket.create_connection(("127.0.0.1", port)):
            wait_for("the loop to hold it", lambda: protocol.registry.count == 1, timeout_s=5)
        # a door that fails gives the port to the event loop: it answers on, stops too

        def broken() -> float:
            raise RuntimeError("a bug in the door")

        door._wait_s = broken  # type: ignore[method-assign]
        door._wake_w.send(b"x")
        wait_for("the loop to take the port", lambda: bool(server.servers), timeout_s=5)
        assert _exchange(port, get)[0].startswith(b"HTTP/1.1 200 ")
        assert _exchange(port, stop)[0].startswith(b"HTTP/1.1 200 ")
        assert door.answered == 3 and ran[-1] == ("/api/v1/robot/stop", thread.name)
    finally:
        server.should_exit = True
        thread.join(10)
    assert not thread.is_alive()


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_the_doors_answer_reads_as_uvicorns_status_line_and_access_line() -> None:
    """The status line with its reason phrase, the access line with the query (as uvicorn's
    h11 protocol writes them for the same request on the event loop)."""

    async def app(scope: Any, receive: Any, send: Any) -> None:
        head = [(b"content-length", b"2")]
        await send({"type": "http.response.start", "status": 404, "headers": head})
        await send({"type": "http.response.body", "body": b"no"})

    conn = h11.Connection(h11.SERVER)
    conn.receive_data(b"POST /api/v1/jobs/7/stop?why=x HTTP/1.1\r\nHost: x\r\n\r\n")
    scope = stop_scope(conn.next_event(), peer=("127.0.0.1", 5123))
    assert scope is not None
    access = logging.getLogger("uvicorn.access")
    lines, level = _Lines(), access.level
    access.addHandler(lines)
    access.setLevel(logging.INFO)
    ours, theirs = socket.socketpair()
    ours.setblocking(False)
    loop = asyncio.new_event_loop()
    try:
        answer = answer_stop(app, ours, conn, scope, default_headers=[], loop=loop)
        loop.run_until_complete(answer)
        got = theirs.recv(65536)
    finally:
        loop.close()
        theirs.close()
        access.removeHandler(lines)
        access.setLevel(level)
    assert got.startswith(b"HTTP/1.1 404 Not Found\r\n") and got.endswith(b"\r\n\r\nno")
    assert lines.lines == ['127.0.0.1:5123 - "POST /api/v1/jobs/7/stop?why=x HTTP/1.1" 404']


def _read_to_end(s: socket.socket) -> tuple[bytes, str]:
    got = b""
    try:
        while chunk := s.recv(4096):
            got += chunk
    except OSError as exc:  # a reset, or no end within the socket's timeout
        return got, repr(exc)
    return got, "end"


def test_a_request_pipelined_behind_a_stop_the_door_answered_is_not_processed() -> None:
    """A client that pipelines a request behind a stop gets the stop's answer, saying
    ``Connection: close``, then the connection's end, and the request behind it is NOT
    processed (RFC 9112 9.6: a server that sent "close" processes no further request; the
    client retries it on a new connection). Before: on a kept-alive connection, the event
    loop read on beside the door: it ran the request behind the stop, its answer lost after
    the door's end of the connection (or written before the stop's), or took the stop itself
    (the door lost the race, a hop on a busy loop)."""
    ran: list[tuple[str, str]] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return
        ran.append((scope["path"], threading.current_thread().name))
        await receive()
        head = [(b"content-length", b"2")]
        await send({"type": "http.response.start", "status": 200, "headers": head})
        await send({"type": "http.response.body", "body": b"ok"})

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    protocol = bounded_h11(ConnectionLimits(head_timeout_s=5))
    config = uvicorn.Config(app, port=port, http=protocol, lifespan="off", log_level="warning")
    fake = SimpleNamespace(state=SimpleNamespace(ctx=SimpleNamespace(tokens=_Tokens())))
    server = DoorServer(config, app=fake)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for("the server", lambda: server.started, timeout_s=10)
    stop = b"POST /api/v1/robot/stop HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer op\r\n\r\n"
    behind = b"POST /api/v1/patients HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n{}"
    get = b"GET /api/v1/devices HTTP/1.1\r\nHost: x\r\n\r\n"
    try:
        door = server.door
        assert door is not None
        for kept_alive in (False, True, True, True):
            ran.clear()
            with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
                if kept_alive:
                    c.sendall(get)
                    got = b""
                    while not got.endswith(b"ok"):
                        got += c.recv(4096)
                    wait_for("the door to watch it", lambda: door._watched, timeout_s=10)
                    ran.clear()
                c.sendall(stop + behind)
                answer, end = _read_to_end(c)
            assert answer.startswith(b"HTTP/1.1 200 ") and answer.count(b"HTTP/1.1 ") == 1
            assert b"connection: close" in answer.lower() and end == "end", (answer, end)
            time.sleep(0.2)  # what the loop would have run behind it, had it read it
            assert ran == [("/api/v1/robot/stop", "octservo-stop-loop")], (kept_alive, ran)
        # a kept-alive connection the door leaves to the loop is read on (its reading given
        # back), many times over
        with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
            for _ in range(3):
                c.sendall(get)
                got = b""
                while not got.endswith(b"ok"):
                    got += c.recv(4096)
                wait_for("the door to watch it", lambda: door._watched, timeout_s=10)
    finally:
        server.should_exit = True
        thread.join(10)
    assert not thread.is_alive()
