"""The stop door: the port's connections accepted on a thread of their own, and the stop lane
answered there, off the event loop (issue 27).

Why: the event loop accepts the port's connections in the order they came and sets each one
up (its transport, ``connection_made``, its first read) before it reads the next one's
request; a stop sent with a burst of 1000 new connections waited 0.45-1.2 s for the loop to
reach it (measured), whatever the stop lane did after.

So the loop does not accept: ``StopDoor``'s thread does, and looks at each new connection's
first bytes without taking them (``MSG_PEEK``). A connection whose request head is a stop
lane's request (``server.api.inflight.in_stop_lane``: ``POST /api/v1/robot/stop`` or
``/jobs/{id}/stop``, no body) with a token the in-memory cache knows for a role that may
stop (operator; lims for a job) is answered by the same ASGI app (every middleware, the
route's own auth, its halt, its audit, its answer), run on the door's own event loop in a
thread of its own, and then closed. Every other connection (no bytes within ``LOOK_S``,
another request, a stop with a body, an unknown token, the oldest of more than
``MAX_LOOKING`` being looked at) is handed to the event loop untouched, its bytes unread,
where it is served exactly as before (its caps, its deadlines, its 401).

A kept-alive connection (a console's, a LIMS's pooled one: a browser's ``fetch`` and an
HTTP client's pool send the stop on the idle connection they hold) is the event loop's, but
``watch`` lets the door see its next request first: as its response completes, the loop's
protocol (``server.api.door_server``) hands the door a copy of its descriptor (``dup``) and
pauses its own reading; the door peeks when bytes come and answers a stop there as above,
then has the loop close its side (``Connection: close``: a request pipelined behind the stop
is not processed, RFC 9112 9.6), and drops the copy for anything else at once, the loop's
reading given back with the bytes unread. At most ``MAX_WATCHED`` (the newest); the loop's
``unwatch`` when it closes the connection. The answer itself: ``stop_answer.take_stop``.

What it does not cover: HTTPS (the bytes are TLS: ``serve --ssl-certfile`` serves as before,
without the door), a stop whose head comes more than ``LOOK_S`` after its connection, in
more than one piece on a kept-alive one, or right behind a response (before the door
watches): those take the event loop's stop lane, as before. A hardware e-stop must still back
the rig: this bounds what one process can, not a machine out of CPU.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import h11

from server.api.door_calls import door_calls
from server.api.stop_answer import take_stop
from server.api.stop_triage import MAX_HEAD_BYTES, Triage, triage
from server.services.runner import serves_stops_only

__all__ = [
    "LOOK_S",
    "MAX_LOOKING",
    "MAX_WATCHED",
    "StopDoor",
    "Watch",
]

log = logging.getLogger("octservo.api")

#: How long a new connection's first bytes are waited for before it goes to the event loop.
LOOK_S = 0.2
#: Connections looked at at once (past it the oldest goes to the event loop): half of what
#: the connection caps leave spare of the descriptors (``connections.FD_RESERVE``).
MAX_LOOKING = 256
#: Idle kept-alive connections watched at once (past it the oldest is dropped: the loop's
#: alone): the other half of what ``connections.FD_RESERVE`` leaves spare.
MAX_WATCHED = 256
#: How long accepting pauses when it fails (out of descriptors), as asyncio's accept does.
ACCEPT_PAUSE_S = 1.0
#: Partial stop heads looked at again each round (past it, passed), and how often.
MAX_PARTIAL = 32
PARTIAL_EVERY_S = 0.005


def _nothing() -> None:
    return None


@dataclasses.dataclass(eq=False)
class Watch:
    """An idle kept-alive connection of the event loop's, watched on a copy of its descriptor
    (``fd``, the door's to close); ``open`` until the door drops or takes it. The loop does
    not read it meanwhile (its reading paused): ``give_back`` (from the door's thread) lets
    it read again when the door leaves it the next request; ``close`` closes the loop's side
    after the door answered a stop on it (``Connection: close``: nothing more is read)."""

    fd: int
    peer: Any
    open: bool = True
    give_back: Callable[[], None] = _nothing
    close: Callable[[], None] = _nothing


class StopDoor:
    """The accepting thread and the stop lane's own event loop (see the module docstring).
    ``adopt`` takes the connections' descriptors for the event loop (from the door's thread);
    ``app`` is the ASGI app as uvicorn runs it; ``admits`` the token check of ``triage``;
    ``default_headers`` uvicorn's ``date`` and ``server`` headers, read at each answer;
    ``take_over`` gives the listener to the event loop if the door's thread ever fails."""

    def __init__(
        self,
        *,
        listener: socket.socket,
        app: Any,
        admits: Callable[[dict[str, Any]], bool],
        adopt: Callable[[list[int]], None],
        default_headers: Callable[[], list[tuple[bytes, bytes]]],
        take_over: Callable[[socket.socket], None],
        root_path: str = "",
    ) -> None:
        self.listener = listener
        self.take_over = take_over
        self._failed = False
        self.app = app
        self.admits = admits
        self.adopt = adopt
        self.default_headers = default_headers
        self.root_path = root_path
        self.answered = 0
        self.accepted = 0  # connections accepted so far (the port's business)
        self.calls = door_calls()
        self._looking: dict[int, tuple[float, Any]] = {}  # descriptor → (deadline, peer)
        self._partial: dict[int, None] = {}  # the watched ones with part of a stop's head
        self._watched: dict[int, Watch] = {}  # the loop's idle ones: descriptor's copy → it
        self._asks: deque[tuple[bool, Watch]] = deque()  # from the loop: (watch?, which)
        self._asking = threading.Lock()
        self._gone = False  # the door's thread has ended: no watching
        self._woken = False  # a wake-up is on its way to the door's thread
        self._paused_until = 0.0  # accepting paused (out of descriptors) until then
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        for end in (self._wake_r, self._wake_w):
            end.setblocking(False)
        self._closed = threading.Event()
        self.loop = asyncio.new_event_loop()
        serves_stops_only(self.loop)  # its stops halt on its own thread
        self._threads = [
            threading.Thread(target=self._accepting, name="octservo-stop-door", daemon=True),
            threading.Thread(target=self.loop.run_forever, name="octservo-stop-loop", daemon=True),
        ]

    def start(self) -> None:
        self.listener.setblocking(False)
        self._selector.register(self.listener, selectors.EVENT_READ)
        self._selector.register(self._wake_r, selectors.EVENT_READ)
        for t in self._threads:
            t.start()

    def close(self) -> None:
        """Stop accepting (the listener closed); the connections being looked at go to the
        event loop; the stops being answered get ``timeout_s`` to end."""
        if self._closed.is_set():
            return
        self._closed.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._threads[0].join(5.0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._threads[1].join(5.0)

    def watch(
        self,
        fd: int,
        peer: Any,
        *,
        give_back: Callable[[], None] = _nothing,
        close: Callable[[], None] = _nothing,
    ) -> Watch | None:
        """From the event loop's thread: watch its idle connection ``fd`` for a stop (see the
        module docstring and ``Watch``); None when the door is closed or no descriptor is
        left (then ``give_back`` is not called: the loop reads on)."""
        with self._asking:
            if self._gone:
                return None
            try:
                watch = Watch(fd=self.calls.dup(fd), peer=peer, give_back=give_back, close=close)
            except OSError:
                return None
            self._ask(True, watch)
        return watch

    def unwatch(self, watch: Watch) -> None:
        """From the event loop's thread: the loop reads ``watch``'s connection or closed it."""
        with self._asking:
            if not self._gone:
                self._ask(False, watch)

    def _ask(self, watch: bool, which: Watch) -> None:
        self._asks.append((watch, which))
        if not self._woken:  # once until the door looks (it clears it, then reads the asks)
            self._woken = True
            self.calls.wake(self._wake_w.fileno())

    # -- the door's thread ------------------------------------------------------------------
    def _accepting(self) -> None:
        try:
            while not self._closed.is_set():
                passed: list[int] = []
                # the watched kept-alive ones first (the loop reads them once it turns), the
                # listener last (accepting in batches lost a new stop behind the adoptions)
                ready = sorted(self._selector.select(self._wait_s()), key=self._turn)
                for key, _ in ready:
                    if key.fileobj is self.listener:
                        self._accept(passed)
                    elif key.data is not None:
                        self._look_watched(key.data)
                    elif key.fileobj is self._wake_r:
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(4096)
                    else:
                        self._selector.unregister(key.fd)  # its bytes stay readable: peeked
                        self._look(key.fd, passed)
                self._answer_asks()
                for fd in list(self._partial):
                    self._look(fd, passed)
                if self._paused_until and time.monotonic() >= self._paused_until:
                    self._paused_until = 0.0
                    self._selector.register(self.listener, selectors.EVENT_READ)
                self._expire(passed)
                if passed:
                    self.adopt(passed)
        except Exception:  # a bug here must not close the port: the event loop takes it
            log.exception("the stop door failed; the event loop accepts the port from now on")
            self._failed = True
        finally:
            self._close_all()

    def _wait_s(self) -> float:
        """Until the first deadline, or the next look at a partial stop head."""
        now = time.monotonic()
        first = next(iter(self._looking.values()))[0] if self._looking else now + 1.0
        if self._paused_until:
            first = min(first, self._paused_until)
        wait_s = first - now if not self._partial else min(first - now, PARTIAL_EVERY_S)
        return max(0.0, wait_s)

    def _expire(self, passed: list[int]) -> None:
        """Hand over the connections past their ``LOOK_S`` (in the order they came, which
        is their deadlines' order)."""
        now = time.monotonic()
        while self._looking:
            fd, (deadline_s, _) = next(iter(self._looking.items()))
            if deadline_s > now:
                return
            self._forget(fd)
            passed.append(fd)

    def _forget(self, fd: int) -> None:
        self._looking.pop(fd, None)
        if self._partial.pop(fd, None) is None:
            with contextlib.suppress(KeyError):
                self._selector.unregister(fd)

    def _close_all(self) -> None:
        with self._asking:  # no more asks; those made are answered here
            self._gone = True
        self._answer_asks()
        for watch in list(self._watched.values()):
            self._drop(watch)
        rest = list(self._looking)
        for fd in rest:
            self._forget(fd)
        if rest:
            self.adopt(rest)
        self._selector.close()
        if self._failed and not self._closed.is_set():
            self.take_over(self.listener)
        else:
            self.listener.close()
        self._wake_r.close()
        self._wake_w.close()

    def _turn(self, ready: tuple[selectors.SelectorKey, int]) -> int:
        key = ready[0]
        return 0 if key.data is not None else 2 if key.fileobj is self.listener else 1

    def _accept(self, passed: list[int]) -> None:
        """Every connection waiting: looked at at once (a client sends its request with its
        connection: under a burst, its bytes are there), else watched for ``LOOK_S``."""
        while True:
            try:
                got = self.calls.accept(self.listener)
            except OSError as exc:  # e.g. out of descriptors: a pause, as asyncio's own accept
                log.warning("the stop door could not accept a connection: %s", exc)
                self._selector.unregister(self.listener)
                self._paused_until = time.monotonic() + ACCEPT_PAUSE_S
                return
            if got is None:
                return
            fd, peer = got
            self.accepted += 1
            if len(self._looking) >= MAX_LOOKING:  # the oldest one's turn is up: the newest
                oldest = next(iter(self._looking))  # is looked at (the registry's rule too)
                self._forget(oldest)
                passed.append(oldest)
            self._looking[fd] = (time.monotonic() + LOOK_S, peer)
            self._look(fd, passed)

    def _look(self, fd: int, passed: list[int]) -> None:
        """Decide on ``fd`` (watched, not in the selector) from its first bytes: passed, its
        stop answered, or watched again (nothing yet: in the selector; part of a stop's head:
        looked at again each round, at most ``MAX_PARTIAL`` of them)."""
        data = self.calls.peek(fd, MAX_HEAD_BYTES)
        if data is None:
            verdict, scope, conn, head_bytes = ("none yet", None, None, 0)
        else:
            verdict, scope, conn, head_bytes = self._triage(data, peer=self._looking[fd][1])
        self._partial.pop(fd, None)
        if verdict == "none yet":
            self._selector.register(fd, selectors.EVENT_READ)
        elif verdict == "wait" and len(self._partial) < MAX_PARTIAL:
            self._partial[fd] = None
        elif verdict == "stop" and scope is not None and conn is not None:
            self._looking.pop(fd)
            self._take(fd, scope, conn, head_bytes)
        else:
            self._looking.pop(fd)
            passed.append(fd)

    def _triage(self, data: bytes, *, peer: Any) -> Triage:
        """``triage`` of a head's first bytes (none: the connection's end, passed)."""
        if data:
            try:
                return triage(data, admits=self.admits, peer=peer)
            except Exception:  # the event loop answers what the door could not read
                log.exception("the stop door could not read a request head; passed on")
        return ("pass", None, None, 0)

    def _answer_asks(self) -> None:
        """The loop's asks, in its order: watch its idle connections, or no longer."""
        self._woken = False
        while self._asks:
            watch, which = self._asks.popleft()
            if not watch:
                self._drop(which)
            elif self._gone:
                which.open = False
                os.close(which.fd)
                which.give_back()
            else:
                if len(self._watched) >= MAX_WATCHED:
                    self._drop(next(iter(self._watched.values())))
                self._watched[which.fd] = which
                self._selector.register(which.fd, selectors.EVENT_READ, which)

    def _drop(self, watch: Watch) -> None:
        """No longer watch it: its copy closed, the loop's to read again."""
        if watch.open:
            watch.open = False
            del self._watched[watch.fd]
            self._selector.unregister(watch.fd)
            os.close(watch.fd)
            watch.give_back()

    def _look_watched(self, watch: Watch) -> None:
        """Bytes (or its end) on an idle connection of the loop's: a stop answered here."""
        if (data := self.calls.peek(watch.fd, MAX_HEAD_BYTES)) is None:
            return  # the loop read them first
        verdict, scope, conn, head_bytes = self._triage(data, peer=watch.peer)
        if verdict != "stop" or scope is None or conn is None:
            self._drop(watch)
            return
        watch.open = False
        del self._watched[watch.fd]
        self._selector.unregister(watch.fd)
        self._take(watch.fd, scope, conn, head_bytes, then=watch.close)

    def _take(
        self,
        fd: int,
        scope: dict[str, Any],
        conn: h11.Connection,
        head_bytes: int,
        *,
        then: Callable[[], None] = _nothing,
    ) -> None:
        """Answer the stop peeked on ``fd`` on the door's event loop (``take_stop``); ``then()``
        once it is answered (a watched one: the loop's side closed)."""
        scope["root_path"] = self.root_path
        if take_stop(
            self.app,
            fd,
            conn,
            scope,
            head_bytes=head_bytes,
            default_headers=self.default_headers,
            loop=self.loop,
            then=then,
        ):
            self.answered += 1
