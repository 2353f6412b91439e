"""uvicorn's server with the stop door (``server/api/stop_door.py``) accepting its port: what
``octservo serve`` runs over plain HTTP (and ``octservo bench api --http serve``)."""

from __future__ import annotations

import asyncio
import gc
import logging
import os
import socket
import sys
from collections.abc import Callable
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.server import STARTUP_FAILURE

from server.api.quiet_gc import QuietCollector
from server.api.stop_answer import cached_stopper
from server.api.stop_door import StopDoor, Watch

__all__ = ["DoorServer"]

log = logging.getLogger("uvicorn.error")


class DoorServer(uvicorn.Server):
    """``uvicorn.Server`` whose listening socket the stop door accepts on; the connections it
    passes are served by uvicorn's protocol on the event loop as ever. ``app``: the app
    whose ``state.ctx.tokens`` the door checks a stop's token in (not TLS: see the door);
    ``freeze``: what startup made frozen out of the cyclic collector's way (``gc.freeze``),
    and the full collections moved off floods (``server.api.quiet_gc``)."""

    def __init__(self, config: uvicorn.Config, *, app: Any, freeze: bool = False) -> None:
        super().__init__(config)
        self._fastapi = app
        self._freeze = freeze
        self.door: StopDoor | None = None
        self.full_gc: QuietCollector | None = None

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        if self.config.is_ssl:
            raise ValueError("the stop door reads plain HTTP: serve HTTPS with uvicorn.Server")
        await self.lifespan.startup()
        if self.lifespan.should_exit:
            sys.exit(STARTUP_FAILURE)
        config = self.config
        try:
            listener = sockets[0] if sockets else self._bind()
            listener.listen(config.backlog)
        except OSError as exc:
            log.error(exc)
            await self.lifespan.shutdown()
            sys.exit(STARTUP_FAILURE)
        loop = asyncio.get_running_loop()

        # uvicorn types its protocol class as a bare asyncio.Protocol; it takes these three.
        protocol_class: Any = watched_protocol(config.http_protocol_class, lambda: self.door)

        def create_protocol() -> asyncio.Protocol:
            protocol: asyncio.Protocol = protocol_class(
                config=config, server_state=self.server_state, app_state=self.lifespan.state
            )
            return protocol

        def adopt_here(batch: list[int]) -> None:
            for fd in batch:
                sock = socket.socket(fileno=fd)
                task = loop.create_task(loop.connect_accepted_socket(create_protocol, sock))
                task.add_done_callback(_closed_if_failed(sock))

        def adopt(batch: list[int]) -> None:  # from the door's thread
            try:
                loop.call_soon_threadsafe(adopt_here, batch)
            except RuntimeError:  # the loop has closed: nobody to serve them
                for fd in batch:
                    os.close(fd)

        def take_over(sock: socket.socket) -> None:  # from the door's thread, if it failed
            async def serve_here() -> None:
                server = await loop.create_server(
                    create_protocol, sock=sock, backlog=config.backlog
                )
                self.servers.append(server)

            asyncio.run_coroutine_threadsafe(serve_here(), loop)

        self.servers = []
        self.door = StopDoor(
            listener=listener,
            app=config.loaded_app,
            admits=cached_stopper(
                lambda: getattr(self._fastapi.state, "ctx", None) and self._fastapi.state.ctx.tokens
            ),
            adopt=adopt,
            take_over=take_over,
            default_headers=lambda: self.server_state.default_headers,
            root_path=config.root_path,
        )
        # What startup made (the app, its rig, the imported libraries: ~300 000 objects)
        # lives for good: out of the cyclic collector's way. A full collection walked it all,
        # 430-580 ms with every thread stopped (measured under a flood, a job running), the
        # e-stop's answer with them; with it frozen, 110-155 ms (what came after startup).
        if self._freeze:  # the server's own process (a test's is not frozen for good)
            gc.collect()
            gc.freeze()
            # and no full collection in a flood (server/api/quiet_gc.py): the slowest 5 % of
            # the presses under `octservo bench estop` had one (a 158 ms median pause)
            door = self.door
            self.full_gc = QuietCollector(accepted=lambda: door.accepted)
            self.full_gc.start()
        self.door.start()
        if not sockets:
            self._log_started_message([listener])
        self.started = True

    def _tokens(self) -> Any:
        """The app's token cache, None before its lifespan made it."""
        ctx = getattr(self._fastapi.state, "ctx", None)
        return None if ctx is None else ctx.tokens

    def _bind(self) -> socket.socket:
        host = self.config.host
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        return socket.create_server((host, self.config.port), family=family)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        if self.door is not None:  # no new connection, then uvicorn's own shutdown
            await asyncio.to_thread(self.door.close)
        if self.full_gc is not None:
            await asyncio.to_thread(self.full_gc.close)
        await super().shutdown(sockets=sockets)


def watched_protocol(base: Any, door: Callable[[], StopDoor | None]) -> Any:
    """``base`` (uvicorn's h11 protocol) whose idle kept-alive connections ``door()`` watches
    for a stop (``StopDoor.watch``): from each response's end until the loop reads the next
    request or the connection closes. Other protocols (httptools) are left as they are."""
    if not issubclass(base, H11Protocol):
        return base

    class Watched(base):
        _watch: Watch | None = None

        def on_response_complete(self) -> None:
            super().on_response_complete()
            conn, d = self.conn, door()
            idle = conn.our_state is h11.IDLE and conn.their_state is h11.IDLE
            idle = idle and not conn.trailing_data[0] and not self.transport.is_closing()
            if d is not None and idle and self._watch is None:
                fd = self.transport.get_extra_info("socket").fileno()
                self._watch = d.watch(fd, self.client, give_back=self._given, close=self._taken)
                if self._watch is not None:  # the door reads its next request first
                    self.flow.pause_reading()

        def _given(self) -> None:  # from the door's thread: the next request is the loop's
            self.loop.call_soon_threadsafe(self._read_again)

        def _read_again(self) -> None:
            self._watch = None
            self.flow.resume_reading()

        def _taken(self) -> None:  # from the door's loop: it answered a stop here, "close"
            self.loop.call_soon_threadsafe(self._closed_by_door)

        def _closed_by_door(self) -> None:
            self._watch = None
            if not self.transport.is_closing():  # no request after the stop is read (RFC
                self.transport.close()  # 9112 9.6: none is processed after a "close")

        def handle_events(self) -> None:
            if self._watch is not None:  # the loop reads the next request itself
                self._unwatch()
            super().handle_events()

        def handle_websocket_upgrade(self, event: h11.Request) -> None:
            self._unwatch()
            super().handle_websocket_upgrade(event)

        def connection_lost(self, exc: Exception | None) -> None:
            self._unwatch()
            super().connection_lost(exc)

        def _unwatch(self) -> None:
            watch, self._watch, d = self._watch, None, door()
            if watch is not None and d is not None:
                d.unwatch(watch)

    Watched.__name__ = Watched.__qualname__ = f"Watched{base.__name__}"
    return Watched


def _closed_if_failed(sock: socket.socket) -> Any:
    def done(task: asyncio.Task[Any]) -> None:
        if not task.cancelled() and task.exception() is not None:
            log.warning("a connection could not be served: %s", task.exception())
            sock.close()

    return done
