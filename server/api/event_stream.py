"""A job's Server-Sent Events on the wire, each event's bytes built once for every stream.

FastAPI's SSE responses cost the event loop, per event and per client, a producer task, two
memory streams, a timeout scope (the keep-alive) and a checkpoint before the bytes reach the
server: measured under ``octservo bench api`` (100 streams), about as much again as sending
them, and all of it in a burst when an iteration's event goes out to every stream at once,
while the GETs due then wait. Here a stream is one task that takes the job's next event
and sends its frame (``JobEvent.wire_frame``, encoded once; the bytes FastAPI's encoder
sends), and the response's own task listens for the client's disconnect and sends the
keep-alive comment when the stream has been idle for ``PING_S``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncGenerator

from starlette.responses import Response
from starlette.types import Receive, Scope, Send

from server.services.errors import NotFound
from server.services.events import JobEvent

#: Idle seconds before a keep-alive comment (FastAPI's interval: proxies keep the stream).
PING_S = 15.0
PING = b": ping\n\n"


class JobEventStream(Response):
    """The ASGI response of ``GET /jobs/{id}/events`` (see the module docstring)."""

    media_type = "text/event-stream"

    def __init__(
        self, events: AsyncGenerator[JobEvent, None], *, job_id: int, status_code: int = 200
    ) -> None:
        # ``status_code``: the 200 FastAPI's OpenAPI reads off the class's signature.
        super().__init__(status_code=status_code)
        # The headers of FastAPI's SSE responses; no content-length (``Response`` sets a 0).
        self.raw_headers = [
            (b"content-type", b"text/event-stream; charset=utf-8"),
            (b"cache-control", b"no-cache"),
            (b"x-accel-buffering", b"no"),
        ]
        self._events = events
        self._job_id = job_id
        self._last_sent = time.monotonic()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        start = {"type": "http.response.start", "status": self.status_code}
        await send({**start, "headers": self.raw_headers})
        pump = asyncio.ensure_future(self._pump(send))
        listen = asyncio.ensure_future(receive())
        try:
            while not pump.done():
                await asyncio.wait(
                    {pump, listen}, timeout=PING_S, return_when=asyncio.FIRST_COMPLETED
                )
                if listen.done():
                    if listen.result()["type"] == "http.disconnect":
                        return  # the client went away: the pump is cancelled below
                    listen = asyncio.ensure_future(receive())
                elif not pump.done() and time.monotonic() - self._last_sent >= PING_S:
                    self._last_sent = time.monotonic()
                    await send({"type": "http.response.body", "body": PING, "more_body": True})
            pump.result()  # an error in the stream is the response's error
            await send({"type": "http.response.body", "body": b"", "more_body": False})
        finally:
            listen.cancel()
            if not pump.done():
                pump.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await pump  # the job's subscription is given back (the generator closed)

    async def _pump(self, send: Send) -> None:
        async with contextlib.aclosing(self._events) as events:
            try:
                async for event in events:
                    self._last_sent = time.monotonic()
                    body = event.wire_frame
                    await send({"type": "http.response.body", "body": body, "more_body": True})
            except NotFound:
                detail = json.dumps({"detail": f"there is no job {self._job_id}"})
                body = f"event: error\ndata: {detail}\n\n".encode()
                await send({"type": "http.response.body", "body": body, "more_body": True})
