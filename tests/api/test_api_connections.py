"""The HTTP layer's bounds in process (issue 22, point 2; the flood against a real server is
``test_faults_flood.py``): which idle connection a new one closes over a cap, the stop lane,
the addresses the caps count, a trickling body's deadline, and ``BoundedH11Protocol`` on a
real uvicorn: its head deadline and the WebSocket hand-over."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from kits.faults_kit import wait_for

from server.api.connections import ConnectionLimits, ConnectionRegistry, bounded_h11, peer_key
from server.api.inflight import in_stop_lane
from server.api.middleware import BodyLimitMiddleware


class _Conn:
    """A stand-in for a connection: records its close."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.closed = False
        self.transport = self

    def close(self) -> None:
        self.closed = True

    def __repr__(self) -> str:
        return self.name


def test_over_a_cap_the_oldest_idle_connection_is_closed_never_the_new_one() -> None:
    limits = ConnectionLimits(per_peer=3, total=5, per_peer_in_flight=2, total_in_flight=4)
    reg = ConnectionRegistry(limits)
    a = [_Conn(f"a{i}") for i in range(5)]
    b = [_Conn(f"b{i}") for i in range(2)]

    async def run() -> None:  # the tally's timer needs a loop
        for c in a[:3]:
            reg.opened(c, "10.0.0.1")  # type: ignore[arg-type]
        reg.busy(a[0])  # type: ignore[arg-type]  # a request in flight: never closed
        reg.opened(a[3], "10.0.0.1")  # type: ignore[arg-type]
        assert [c.closed for c in a[:4]] == [False, True, False, False]  # a1, the oldest idle
        reg.idle(a[0])  # type: ignore[arg-type]  # its response done: now the newest idle
        reg.opened(a[4], "10.0.0.1")  # type: ignore[arg-type]
        assert a[2].closed and not a[0].closed and not a[4].closed
        for c in b:
            reg.opened(c, "10.0.0.2")  # type: ignore[arg-type]
        # 5 in all (3 + 2) is the cap: the next one closes the fullest address's oldest idle
        reg.opened(_Conn("b2"), "10.0.0.2")  # type: ignore[arg-type]
        assert a[3].closed and not any(c.closed for c in b)
        reg.forget(a[0])  # type: ignore[arg-type]
        reg.forget(a[0])  # type: ignore[arg-type]  # idempotent
        assert reg.count == 4 and reg.peers["10.0.0.1"].count == 1
        reg.tally.flush()

    asyncio.run(run())


def test_the_stop_lane_is_a_bodyless_post_to_a_stop_route() -> None:
    def scope(method: str, path: str, *headers: tuple[bytes, bytes]) -> dict[str, Any]:
        return {"type": "http", "method": method, "path": path, "headers": list(headers)}

    assert in_stop_lane(scope("POST", "/api/v1/robot/stop"))
    assert in_stop_lane(scope("POST", "/api/v1/jobs/12/stop", (b"content-length", b"0")))
    assert not in_stop_lane(scope("POST", "/api/v1/robot/stop", (b"content-length", b"64")))
    assert not in_stop_lane(scope("POST", "/api/v1/robot/stop", (b"transfer-encoding", b"x")))
    assert not in_stop_lane(scope("GET", "/api/v1/robot/stop"))
    assert not in_stop_lane(scope("POST", "/api/v1/robot/stop/x"))
    assert not in_stop_lane(scope("POST", "/api/v1/jobs/12/stop/../../patients"))
    assert peer_key(("::ffff:10.1.2.3", 1)) == "10.1.2.3"
    assert peer_key(("2001:db8::1", 1)) == peer_key(("2001:db8::2", 1)) == "2001:db8::/64"
    assert peer_key(None) == "local"


def test_a_trickling_body_is_given_up_at_its_deadline() -> None:
    """A byte every 0.5 s never stalls the 1 s stall timeout, but a 100-byte body must come
    within 1 s + 100 B / (100 B/s): a 408 after 2 s, not after the 50 s it would take."""
    sent: list[dict[str, Any]] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        raise AssertionError("the body never arrived whole")

    async def receive() -> dict[str, Any]:
        await asyncio.sleep(0.5)
        return {"type": "http.request", "body": b"x", "more_body": True}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    mw = BodyLimitMiddleware(app, default_bytes=1000, stall_timeout_s=1.0, min_bytes_per_s=100)
    scope = {
        "type": "http",
        "method": "POST",
        "path": "/api/v1/patients",
        "headers": [(b"content-length", b"100"), (b"content-type", b"application/json")],
    }
    t0 = time.monotonic()
    asyncio.run(mw(scope, receive, send))  # type: ignore[arg-type]
    took_s = time.monotonic() - t0
    assert sent[0]["status"] == 408
    assert 1.9 < took_s < 5.0, took_s
    assert b"must come at" in sent[1]["body"]


def test_the_protocol_gives_up_on_a_slow_head_and_lets_websockets_go() -> None:
    """``BoundedH11Protocol`` on a real uvicorn with a 0.5 s head deadline: a connection
    that sends nothing is closed silently, half a head gets a 408 problem, a keep-alive
    connection is closed once idle that long; a WebSocket is handed over and not counted."""
    import socket
    import threading

    import uvicorn
    from websockets.sync.client import connect

    async def app(scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "websocket":
            await receive()
            await send({"type": "websocket.accept"})
            while (await receive())["type"] != "websocket.disconnect":
                pass
        elif scope["type"] == "http":
            headers = [(b"content-length", b"2")]
            await send({"type": "http.response.start", "status": 200, "headers": headers})
            await send({"type": "http.response.body", "body": b"ok"})

    protocol = bounded_h11(ConnectionLimits(head_timeout_s=0.5))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = uvicorn.Config(
        app, port=port, http=protocol, lifespan="off", log_level="warning", timeout_keep_alive=30
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for("the server", lambda: server.started, timeout_s=10)
    try:
        silent, half, kept = (socket.create_connection(("127.0.0.1", port)) for _ in range(3))
        half.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
        kept.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        response = b""
        while not response.endswith(b"ok"):
            response += kept.recv(4096)
        assert response.startswith(b"HTTP/1.1 200")
        with connect(f"ws://127.0.0.1:{port}/", open_timeout=5) as ws:
            wait_for("3 connections counted", lambda: protocol.registry.count == 3, timeout_s=5)
            t0 = time.monotonic()
            for sock in (silent, half, kept):
                sock.settimeout(5)
            answers = [sock.recv(4096) for sock in (silent, half, kept)]
            took_s = time.monotonic() - t0
            assert answers[0] == b"" and answers[2] == b"", answers
            assert answers[1].startswith(b"HTTP/1.1 408 Request Timeout\r\n"), answers[1]
            assert b"application/problem+json" in answers[1] and b"head-timeout" in answers[1]
            assert took_s < 3.0, took_s
            ws.send("still here")  # the WebSocket outlives the deadline
            assert protocol.registry.count == 0 and not protocol.registry.peers
        for sock in (silent, half, kept):
            sock.close()
    finally:
        server.should_exit = True
        thread.join(10)
