"""What one client's connections may hold, and why no flood of them can starve the stop.

uvicorn bounds neither how long a connection may take to send its request head nor how many
connections one address may hold; ``limit_concurrency`` (which ``serve`` used to set) answers
503 to *every* request past that many connections, the e-stop included. Here instead, in the
HTTP layer (``BoundedH11Protocol``, uvicorn's h11 protocol with four additions):

- **A deadline for the request head**: ``head_timeout_s`` from the connection, or from the
  end of the previous response, until the header block is complete; past it the connection
  is closed (a 408 problem first when part of a head came). Idle connections close sooner
  after a response: uvicorn's keep-alive timeout (5 s, ``server/cli/serve.py``).
- **Connection caps per address and in all**, enforced by closing the *oldest* connection
  that has no request in flight (idle, or its head still incomplete) of that address, or of
  the address holding the most connections, when a new one arrives over a cap; never by
  refusing the new one, so a fresh connection always gets its request read.
- The caps stay below the process's file-descriptor limit (raised to its hard limit at
  ``serve`` start) with ``FD_RESERVE`` to spare: ``accept()`` never fails for want of one
  (asyncio then stops accepting for a second at a time).

and in the app (``server/api/inflight.py``): requests in flight are bounded per address and in
all (a 503 problem with ``Retry-After`` past either, the connection closed), bodies must keep
arriving (``BodyLimitMiddleware``: 408 after a 10 s stall, or past a minimum rate), and the
**stop lane** (a ``POST /api/v1/robot/stop`` or ``POST /api/v1/jobs/{id}/stop`` without a
body) is neither counted nor refused.

Why the operator's stop cannot be starved, step by step:

1. *Its connection is accepted*: the listen backlog is 2048 and the loop accepts whenever it
   turns; descriptors never run out (the caps are below the limit); no cap refuses it.
2. *Its head is read*: a new connection is the newest, so eviction reaches it last: after
   ``per_peer`` newer ones from its own address, or when its address is the fullest one
   with idle connections (a flood from one other address is that one itself). Its head
   comes with it and is read at the loop's next turn; then it has a request in flight.
3. *It reaches its route*: the stop lane is exempt from the in-flight limits; without a body
   ``BodyLimitMiddleware`` has nothing to wait for; ``POST /robot/stop`` skips idempotency.
4. *The route acts at once*: it authenticates from the in-memory token cache and halts the
   robot on threads of its own (the stop lane, ``services.runner.STOP_LANE``), without a
   database session or a request worker.
5. *The loop is free to run it*: held connections cost nothing while they wait; what they
   send is bounded (h11's 64 KiB head cap, the body limits), and past the in-flight limits
   they are answered at once and closed.

A stop that carries a body is an ordinary request (the lane takes none: a body could be
stalled), and so is a stop behind a DB-bound ``Idempotency-Key`` on ``/jobs/{id}/stop``.
What this cannot bound is the *rate* of new connections or requests: each costs the loop its
accept and its answer, in the order they came, so a stop sent amid a burst of 1000 requests
waited for the burst (0.45-1.2 s beside a running job on the 2-core machine). Over plain
HTTP ``serve`` therefore lets the stop door accept the port (``server/api/stop_door.py``,
issue 27): a thread of its own looks at each new connection's first bytes and answers a
stop lane's request there, the event loop's queue aside; every other connection comes here
untouched. A sustained flood still slows everything else alike; a hardware e-stop must back
the rig against a machine out of CPU.
"""

from __future__ import annotations

import asyncio
import dataclasses
import ipaddress
import json
import logging
import sys
from typing import Any, ClassVar

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from server.api.problems import PROBLEM_JSON, TYPE_PREFIX

__all__ = [
    "DEFAULT_LIMITS",
    "HEAD_TIMEOUT_S",
    "BoundedH11Protocol",
    "ConnectionLimits",
    "bounded_h11",
    "peer_key",
    "raise_fd_limit",
]

log = logging.getLogger("octservo.api")

#: How long a connection may take to send a complete request head.
HEAD_TIMEOUT_S = 10.0
#: File descriptors kept for the rest of the process: the store, the rig's devices, viser's
#: clients and the 3D view's WebSockets (handed over, no longer counted), the threads'
#: pipes, the logs.
FD_RESERVE = 512
#: The soft descriptor limit asked for where the hard one is unlimited.
FD_WANTED = 65536
#: Never fewer than this many connections in all, whatever the descriptor limit says.
MIN_CONNECTIONS = 64
#: How often the closed connections are summed up in the log.
LOG_EVERY_S = 10.0


@dataclasses.dataclass(frozen=True)
class ConnectionLimits:
    """What the clients of one server may hold at once."""

    head_timeout_s: float = HEAD_TIMEOUT_S
    """From a connection (or its previous response) to a complete request head."""
    per_peer: int = 512
    """Connections of one address (an IPv6 /64); the oldest idle one is closed past it."""
    total: int = 4096
    """Connections in all; the fullest address's oldest idle one is closed past it."""
    per_peer_in_flight: int = 256
    """Requests in progress of one address (the stop lane aside); 503 past it."""
    total_in_flight: int = 1024
    """Requests in progress in all (the stop lane aside); 503 past it."""

    @classmethod
    def for_fd_limit(cls, nofile: int) -> ConnectionLimits:
        """The defaults, lowered to fit ``nofile`` descriptors with ``FD_RESERVE`` to spare
        (requests in flight hold connections that cannot be closed for a new one, so there
        are never more of them than connections)."""
        d = cls()
        total = max(MIN_CONNECTIONS, min(d.total, nofile - FD_RESERVE))
        in_flight = min(d.total_in_flight, total)
        return cls(
            head_timeout_s=d.head_timeout_s,
            per_peer=min(d.per_peer, total),
            total=total,
            per_peer_in_flight=min(d.per_peer_in_flight, in_flight),
            total_in_flight=in_flight,
        )


DEFAULT_LIMITS = ConnectionLimits()


def fd_limit() -> int:
    """This process's soft limit on open file descriptors."""
    if sys.platform == "win32":  # no such limit to read; the defaults
        return DEFAULT_LIMITS.total + FD_RESERVE
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return FD_WANTED if soft == resource.RLIM_INFINITY else int(soft)


def raise_fd_limit() -> int:
    """Raise the soft limit on open file descriptors to the hard one (``serve`` start);
    the soft limit in force after."""
    if sys.platform != "win32":
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = FD_WANTED if hard == resource.RLIM_INFINITY else hard
        if soft != resource.RLIM_INFINITY and soft < want:
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            except (ValueError, OSError) as exc:  # e.g. macOS caps it below an infinite hard
                log.warning("could not raise the file-descriptor limit to %d: %s", want, exc)
    return fd_limit()


def peer_key(client: Any) -> str:
    """The address a connection or request comes from, as the caps count it: the host of
    ``(host, port)``; an IPv6 address by its /64 (one machine's share of a network), an
    IPv4-mapped one as IPv4; ``local`` for a Unix socket."""
    if not client:
        return "local"
    host = str(client[0])
    if ":" not in host:
        return host
    try:
        address = ipaddress.IPv6Address(host.split("%", 1)[0])
    except ValueError:
        return host
    if address.ipv4_mapped is not None:
        return str(address.ipv4_mapped)
    return f"{ipaddress.IPv6Network((address, 64), strict=False).network_address}/64"


class _Tally:
    """Closed connections, summed up in the log every ``LOG_EVERY_S`` (a flood must not
    flood the log)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.flush_at: asyncio.TimerHandle | None = None

    def add(self, why: str) -> None:
        self.counts[why] = self.counts.get(why, 0) + 1
        if self.flush_at is None:
            self.flush_at = asyncio.get_running_loop().call_later(LOG_EVERY_S, self.flush)

    def flush(self) -> None:
        self.flush_at = None
        if self.counts:
            said = ", ".join(f"{n} {why}" for why, n in sorted(self.counts.items()))
            log.warning("closed connections in the last %g s: %s", LOG_EVERY_S, said)
            self.counts.clear()


class _Peer:
    """One address's connections: how many, and its idle ones, oldest first."""

    __slots__ = ("count", "idle")

    def __init__(self) -> None:
        self.count = 0
        self.idle: dict[BoundedH11Protocol, None] = {}  # insertion-ordered


class ConnectionRegistry:
    """The open HTTP connections of one server, by address, for the caps."""

    def __init__(self, limits: ConnectionLimits) -> None:
        self.limits = limits
        self.count = 0
        self.peers: dict[str, _Peer] = {}
        self.where: dict[BoundedH11Protocol, str] = {}
        self.tally = _Tally()

    def opened(self, conn: BoundedH11Protocol, peer: str) -> None:
        """A new connection; closes older idle ones over the caps (never ``conn``)."""
        p = self.peers.get(peer)
        if p is None:
            p = self.peers[peer] = _Peer()
        p.count += 1
        self.count += 1
        self.where[conn] = peer
        while p.count > self.limits.per_peer and p.idle:
            self._evict(next(iter(p.idle)), f"over an address's cap of {self.limits.per_peer}")
        while self.count > self.limits.total and (fullest := self._fullest_with_idle()):
            self._evict(next(iter(fullest.idle)), f"over the cap of {self.limits.total}")
        p.idle[conn] = None  # after the evictions: never itself

    def _fullest_with_idle(self) -> _Peer | None:
        return max((p for p in self.peers.values() if p.idle), key=lambda p: p.count, default=None)

    def _evict(self, conn: BoundedH11Protocol, why: str) -> None:
        self.forget(conn)
        self.tally.add(f"idle {why}")
        conn.transport.close()

    def busy(self, conn: BoundedH11Protocol) -> None:
        """``conn`` has a request in flight: not to be closed for a new connection."""
        peer = self.where.get(conn)
        if peer is not None:
            self.peers[peer].idle.pop(conn, None)

    def idle(self, conn: BoundedH11Protocol) -> None:
        """``conn``'s response is complete: the newest idle connection of its address."""
        peer = self.where.get(conn)
        if peer is not None:
            idle = self.peers[peer].idle
            idle.pop(conn, None)
            idle[conn] = None

    def forget(self, conn: BoundedH11Protocol) -> None:
        """``conn`` is closed or no longer HTTP (a WebSocket); idempotent."""
        peer = self.where.pop(conn, None)
        if peer is None:
            return
        p = self.peers[peer]
        p.idle.pop(conn, None)
        p.count -= 1
        self.count -= 1
        if p.count == 0:
            del self.peers[peer]


def _head_timeout_answer(timeout_s: float) -> bytes:
    """A 408 problem, written raw: h11 has no request to answer yet."""
    body = json.dumps(
        {
            "type": TYPE_PREFIX + "head-timeout",
            "title": "Request Timeout",
            "status": 408,
            "detail": f"the request's header block did not arrive within {timeout_s:g} s; "
            "send it whole, at once",
        }
    ).encode()
    head = (
        "HTTP/1.1 408 Request Timeout\r\n"
        f"content-type: {PROBLEM_JSON}\r\ncontent-length: {len(body)}\r\n"
        "x-content-type-options: nosniff\r\nconnection: close\r\n\r\n"
    )
    return head.encode() + body


class BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request head and its connection
    counted in ``registry`` (see the module docstring). Made per server by ``bounded_h11``."""

    registry: ClassVar[ConnectionRegistry] = ConnectionRegistry(DEFAULT_LIMITS)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]  # as uvicorn's H11Protocol narrows it
        super().connection_made(transport)
        self.registry.opened(self, peer_key(self.client))
        self._arm_head_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_deadline()
        self.registry.forget(self)
        super().connection_lost(exc)

    def handle_events(self) -> None:
        cycle = self.cycle
        super().handle_events()
        if self.cycle is not cycle:  # a request head was read: a request in flight
            self._disarm_head_deadline()
            self.registry.busy(self)

    def handle_websocket_upgrade(self, event: h11.Request) -> None:
        # The transport goes to the WebSocket protocol: this one will see no connection_lost.
        self._disarm_head_deadline()
        self.registry.forget(self)
        super().handle_websocket_upgrade(event)

    def on_response_complete(self) -> None:
        if not self.transport.is_closing():
            self.registry.idle(self)
            self._arm_head_deadline()
        super().on_response_complete()  # may read a pipelined request (handle_events)

    def _arm_head_deadline(self) -> None:
        self._disarm_head_deadline()
        timeout_s = self.registry.limits.head_timeout_s
        self._head_timer = self.loop.call_later(timeout_s, self._head_timed_out)

    def _disarm_head_deadline(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        conn = self.conn
        if conn.our_state is h11.IDLE and conn.their_state is h11.IDLE and conn.trailing_data[0]:
            self.transport.write(_head_timeout_answer(self.registry.limits.head_timeout_s))
            self.registry.tally.add("with a request head incomplete after the deadline")
        else:
            self.registry.tally.add("that sent no request head by the deadline")
        self.registry.forget(self)
        self.transport.close()


def bounded_h11(limits: ConnectionLimits) -> type[BoundedH11Protocol]:
    """A ``BoundedH11Protocol`` class with a registry of its own under ``limits``, for one
    server (``uvicorn.run(app, http=bounded_h11(limits))``)."""
    registry = ConnectionRegistry(limits)
    return type("BoundedH11Protocol", (BoundedH11Protocol,), {"registry": registry})


def describe(limits: ConnectionLimits) -> str:
    """The limits in one line (``serve`` prints it when the descriptor limit lowered them)."""
    return (
        f"at most {limits.total} connections ({limits.per_peer} per address) and "
        f"{limits.total_in_flight} requests in progress ({limits.per_peer_in_flight} per "
        f"address); a request head within {limits.head_timeout_s:g} s"
    )
