"""``JobEventStream``, the response of ``GET /jobs/{id}/events``: it sends each event's frame
(built once for every stream) as the job's generator yields it, ends the body when the
generator ends, sends a keep-alive comment when the stream idles, answers an unknown job with
an ``error`` event, and gives the job's subscription back (the generator closed) as soon as the
client disconnects, not at the job's next event."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncGenerator
from typing import Any

import pytest

from server.api import event_stream
from server.api.event_stream import PING, JobEventStream
from server.services.errors import NotFound
from server.services.events import JobEvent


class _Client:
    """The ASGI side of one connection: what was sent, and a disconnect to trigger."""

    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []
        self.gone = asyncio.Event()
        self._requested = False

    async def receive(self) -> dict[str, Any]:
        if not self._requested:
            self._requested = True
            return {"type": "http.request", "body": b"", "more_body": False}
        await self.gone.wait()
        return {"type": "http.disconnect"}

    async def send(self, message: dict[str, Any]) -> None:
        self.sent.append(message)

    @property
    def body(self) -> bytes:
        return b"".join(m.get("body", b"") for m in self.sent[1:])


def _event(i: int) -> JobEvent:
    return JobEvent(id=3 + i, event="iteration", data={"iteration": i})


def test_frames_in_order_then_the_end() -> None:
    async def events() -> AsyncGenerator[JobEvent, None]:
        for i in range(3):
            yield _event(i)

    async def run() -> _Client:
        c = _Client()
        await JobEventStream(events(), job_id=1)({"type": "http"}, c.receive, c.send)
        return c

    c = asyncio.run(run())
    start = c.sent[0]
    assert start["status"] == 200
    assert (b"content-type", b"text/event-stream; charset=utf-8") in start["headers"]
    assert not any(name == b"content-length" for name, _ in start["headers"])
    assert c.body == b"".join(_event(i).wire_frame for i in range(3))
    assert c.sent[-1] == {"type": "http.response.body", "body": b"", "more_body": False}


def test_a_disconnect_closes_the_generator_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    closed = asyncio.Event()

    async def events() -> AsyncGenerator[JobEvent, None]:
        try:
            yield _event(0)
            await asyncio.sleep(3600)  # a job that sends nothing more for an hour
            yield _event(1)
        finally:
            closed.set()

    async def run() -> float:
        c = _Client()
        task = asyncio.create_task(
            JobEventStream(events(), job_id=1)({"type": "http"}, c.receive, c.send)
        )
        await asyncio.sleep(0.05)
        c.gone.set()
        t = asyncio.get_running_loop().time()
        await asyncio.wait_for(task, 5.0)
        assert closed.is_set()
        return asyncio.get_running_loop().time() - t

    assert asyncio.run(run()) < 1.0


def test_an_idle_stream_is_pinged(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(event_stream, "PING_S", 0.05)

    async def events() -> AsyncGenerator[JobEvent, None]:
        await asyncio.sleep(0.3)
        yield _event(0)

    async def run() -> _Client:
        c = _Client()
        await JobEventStream(events(), job_id=1)({"type": "http"}, c.receive, c.send)
        return c

    c = asyncio.run(run())
    assert c.body.startswith(PING) and c.body.endswith(_event(0).wire_frame)
    assert c.body.count(PING) >= 2


def test_an_unknown_job_is_an_error_event() -> None:
    async def events() -> AsyncGenerator[JobEvent, None]:
        raise NotFound.of("job", 7)
        yield _event(0)  # pragma: no cover (an async generator)

    async def run() -> _Client:
        c = _Client()
        await JobEventStream(events(), job_id=7)({"type": "http"}, c.receive, c.send)
        return c

    assert asyncio.run(run()).body == b'event: error\ndata: {"detail": "there is no job 7"}\n\n'
