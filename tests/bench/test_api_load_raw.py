"""The raw load client of ``octservo bench api`` (``server.bench.api_load_raw``): its SSE
reader counts events and the gaps in their ids whatever the chunking, and its GETs' latency
runs from when each was due, so a server that stalls shows as latency, not as a lower rate
(no coordinated omission)."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from server.bench.api_load_raw import _Getter, _Stream


def test_sse_reader_counts_events_and_gaps_across_chunks() -> None:
    s = _Stream(after_id=4)
    wire = (
        b": ping\n\n"  # a keep-alive comment: no event
        b"id: 5\nevent: iteration\ndata: {}\n\n"
        b"id: 6\r\nevent: iteration\r\ndata: {}\r\n\r\n"
        b'id: 9\nevent: iteration\ndata: {"a": 1}\n\n'  # 7 and 8 dropped
        b"id: 10\nevent: state\ndata: {}\n\n"
    )
    for i in range(0, len(wire), 7):  # chunks that split lines and events anywhere
        s.feed(wire[i : i + 7])
    assert (s.events, s.gaps, s.last_id) == (4, 2, 10)


async def _stalling_server(stall_until: float) -> tuple[asyncio.Server, int]:
    """Answers every GET with a small JSON body, none before ``stall_until``."""
    body = b'{"id": 1}'
    answer = b"HTTP/1.1 200 OK\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body)

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while await reader.readuntil(b"\r\n\r\n"):
                await asyncio.sleep(max(0.0, stall_until - time.perf_counter()))
                writer.write(answer)
        except (asyncio.IncompleteReadError, ConnectionError, asyncio.CancelledError):
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


def test_gets_count_a_stall_from_when_each_was_due() -> None:
    async def run() -> _Getter:
        stall_s = 0.3
        server, port = await _stalling_server(time.perf_counter() + stall_s)
        async with server:
            # One connection: the requests due in the stall cannot even be sent.
            request = b"GET / HTTP/1.1\r\n\r\n"
            g = _Getter(host="127.0.0.1", port=port, request=request, connections=1)
            await g.run(rps=100.0, n=60)  # 0.6 s: the first half due during the stall
        return g

    g = asyncio.run(run())
    assert g.statuses == {"200": 60}
    lat = np.sort(g.latencies_ms)[::-1]
    # The request due at once waited out the whole stall, and those due during it waited for
    # the connection; a client that timed each request from its own send would have seen one
    # slow request and a pause, not this.
    assert lat[0] >= 250.0
    assert lat[14] >= 100.0  # those due in the stall's first 0.2 s waited ≥ 0.1 s
    assert np.median(lat) < 100.0  # those due after it were quick


def test_sse_reader_stops_at_the_jobs_end() -> None:
    """A stream that ended with the job's terminal state is not reopened (it would replay the
    whole job, over and over, and load the server with what no console does)."""
    s = _Stream(after_id=0)
    s.feed(b'event: state\ndata: {"job_id": 1, "state": "running"}\nid: 2\n\n')
    assert not s.ended
    s.feed(b'event: state\ndata: {"job_id": 1, "state": "failed"}\nid: 9\n\n')
    assert s.ended and s.events == 2


def test_the_terminal_states_are_the_stores() -> None:
    from server.bench.api_load_raw import TERMINAL
    from server.store.models import JobState

    assert {s.value for s in JobState if s.terminal} == TERMINAL
