"""The lean load of ``octservo bench api`` (``--client raw``, the default): HTTP/1.1 on raw
asyncio streams, no HTTP library, the SSE readers in a process of their own.

Why: a client that is slower than the server measures itself. The thread-per-stream httpx load
(``--client threads``) ran 116 threads in one interpreter; at 100 streams and 200 GET/s on
2 cores it was starved of CPU and its GETs went out late, which it counted as the server's
latency. Here a request costs a ``write`` and two reads on a keep-alive connection, and an
event a chunk read and a scan for its ``id:`` line (the JSON is not parsed).

- **GETs** (this process): request ``i`` is due at ``t0 + i / rps`` whatever the earlier ones
  took (open loop), on an idle keep-alive connection (a new one when none is idle; its
  connect is counted). Its latency runs from when it was *due*: a request that went out late,
  because this process or the machine was busy, counts as late (no coordinated omission).
  How late the sends went out is reported beside it (``send_late_*``): the client's own
  share of the latency.
- **SSE readers** (a child process, so that a burst of 100 event reads does not delay a
  GET's clock): each follows the job's stream from ``after_id``, dechunks it, and counts the
  events and the gaps in their ids (ids of a job are consecutive); a stream that ends before
  the stop reconnects with ``Last-Event-ID`` and is counted.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing as mp
import resource
import time
from multiprocessing.connection import Connection
from typing import Any
from urllib.parse import urlsplit

#: A job's terminal states (``server.store.models.JobState``; this process imports no server).
TERMINAL = frozenset({"converged", "settled", "failed", "stopped", "interrupted"})
#: Keep-alive connections the GETs may hold at once (past it a due request waits for one).
MAX_GET_CONNECTIONS = 64
#: An idle connection older than this is closed rather than reused: the server closes its
#: idle ones after 5 s (uvicorn's keep-alive, serve's too), and a request sent as it does
#: would fail for the race, not for the server.
IDLE_REUSE_S = 4.0
#: How long the SSE readers may take to connect before the load starts without them.
SSE_READY_TIMEOUT_S = 30.0


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _event_loop_policy() -> None:
    """uvloop where it is installed (uvicorn[standard] brings it): a leaner loop."""
    with contextlib.suppress(ImportError):
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())


class _Conn:
    """One keep-alive HTTP/1.1 connection."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.idle_since = time.monotonic()

    @classmethod
    async def open(cls, host: str, port: int) -> _Conn:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer)

    def close(self) -> None:
        self.writer.close()


def _head_fields(head: bytes) -> tuple[int, dict[bytes, bytes]]:
    """The status code and the header fields (names lowercased) of a response head."""
    lines = head.split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    fields: dict[bytes, bytes] = {}
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        if name:
            fields[name.strip().lower()] = value.strip()
    return status, fields


async def _read_body(conn: _Conn, fields: dict[bytes, bytes]) -> None:
    """Read (and drop) a response's body, by its length or its chunks."""
    if b"content-length" in fields:
        await conn.reader.readexactly(int(fields[b"content-length"]))
        return
    if fields.get(b"transfer-encoding", b"").lower() == b"chunked":
        while (size := int((await conn.reader.readline()).split(b";")[0], 16)) > 0:
            await conn.reader.readexactly(size + 2)
        await conn.reader.readline()


class _Getter:
    """The paced GETs of the module docstring."""

    def __init__(
        self, *, host: str, port: int, request: bytes, connections: int = MAX_GET_CONNECTIONS
    ) -> None:
        self.host, self.port, self.request = host, port, request
        self.idle: list[_Conn] = []
        self.opened = 0
        self.free = asyncio.Semaphore(connections)
        self.latencies_ms: list[float] = []
        self.send_late_ms: list[float] = []
        self.statuses: dict[str, int] = {}

    async def one(self, due: float) -> None:
        async with self.free:
            start = time.perf_counter()
            self.send_late_ms.append(max(0.0, start - due) * 1000.0)
            code = await self._exchange()
            ms = (time.perf_counter() - due) * 1000.0
        self.latencies_ms.append(ms)
        self.statuses[code] = self.statuses.get(code, 0) + 1

    def _take_idle(self) -> _Conn | None:
        """The most recently used idle connection young enough to reuse (older ones close)."""
        while self.idle:
            conn = self.idle.pop()
            if time.monotonic() - conn.idle_since < IDLE_REUSE_S:
                return conn
            conn.close()
        return None

    async def _exchange(self) -> str:
        conn = self._take_idle()
        try:
            if conn is None:
                conn = await _Conn.open(self.host, self.port)
                self.opened += 1
            conn.writer.write(self.request)
            status, fields = _head_fields(await conn.reader.readuntil(b"\r\n\r\n"))
            await _read_body(conn, fields)
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError) as e:
            if conn is not None:
                conn.close()
            return type(e).__name__
        if fields.get(b"connection", b"").lower() == b"close":
            conn.close()
        else:
            conn.idle_since = time.monotonic()
            self.idle.append(conn)
        return str(status)

    async def run(self, *, rps: float, n: int) -> float:
        """Send ``n`` requests at ``rps``; the seconds the sending took."""
        tasks: set[asyncio.Task[None]] = set()
        t0 = time.perf_counter()
        for i in range(n):
            due = t0 + i / rps
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            task = asyncio.create_task(self.one(due))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        sent_s = time.perf_counter() - t0
        if tasks:
            _, late = await asyncio.wait(tasks, timeout=30.0)
            for task in late:
                task.cancel()
            if late:  # never answered: counted, not left out of the percentiles silently
                self.statuses["unanswered"] = len(late)
        for c in self.idle:
            c.close()
        return sent_s


# -- the SSE readers (the child process) ----------------------------------------------------
class _Stream:
    """What one SSE reader saw."""

    def __init__(self, after_id: int) -> None:
        self.last_id = after_id
        self.events = self.gaps = self.reconnects = self.errors = 0
        self.buffer = b""
        self.ended = False
        """The job's terminal state came: its stream ends and is not reopened."""

    def feed(self, data: bytes) -> None:
        """Count the events of a chunk of the stream (split anywhere) and their ids' gaps."""
        self.buffer += data
        *blocks, self.buffer = self.buffer.replace(b"\r\n", b"\n").split(b"\n\n")
        for block in blocks:
            if not block or block.startswith(b":"):  # a keep-alive comment is no event
                continue
            self.events += 1
            lines = block.split(b"\n")
            for line in lines:
                if line.startswith(b"id:"):
                    eid = int(line[3:])
                    if self.last_id and eid > self.last_id + 1:
                        self.gaps += eid - self.last_id - 1
                    self.last_id = max(self.last_id, eid)
                    break
            if b"event: state" in lines:  # rare: its data is read
                data = next(x for x in lines if x.startswith(b"data:"))
                self.ended |= json.loads(data[5:]).get("state") in TERMINAL

    def to_json(self) -> dict[str, Any]:
        return {
            "events": self.events,
            "gaps": self.gaps,
            "reconnects": self.reconnects,
            "errors": self.errors,
        }


async def _follow(
    host: str, port: int, path: str, token: str, s: _Stream, connected: asyncio.Event
) -> None:
    """One SSE reader, until cancelled."""
    first = True
    while not s.ended:
        if not first:
            s.reconnects += 1
            await asyncio.sleep(0.05)
        first = False
        resume = f"Last-Event-ID: {s.last_id}\r\n" if s.last_id else ""
        request = (
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {token}\r\n"
            f"Accept: text/event-stream\r\n{resume}\r\n"
        ).encode()
        conn = None
        try:
            conn = await _Conn.open(host, port)
            conn.writer.write(request)
            status, _ = _head_fields(await conn.reader.readuntil(b"\r\n\r\n"))
            connected.set()
            if status != 200:
                s.errors += 1
                await asyncio.sleep(0.2)
                continue
            s.buffer = b""
            reader = conn.reader
            while (size := int((await reader.readline()).split(b";")[0], 16)) > 0:
                s.feed((await reader.readexactly(size + 2))[:-2])
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError):
            pass
        finally:
            if conn is not None:
                conn.close()


async def _readers(
    url: str, token: str, job_id: int, *, clients: int, after_id: int, pipe: Connection
) -> None:
    u = urlsplit(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    streams = [_Stream(after_id) for _ in range(clients)]
    ready = [asyncio.Event() for _ in streams]
    tasks = [
        asyncio.create_task(_follow(host, port, f"/api/v1/jobs/{job_id}/events", token, s, e))
        for s, e in zip(streams, ready, strict=True)
    ]
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(asyncio.gather(*(e.wait() for e in ready)), SSE_READY_TIMEOUT_S)
    cpu0 = cpu_s()
    pipe.send("ready")
    loop = asyncio.get_running_loop()
    await loop.run_in_executor(None, pipe.recv)  # "stop"
    cpu = cpu_s() - cpu0
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    pipe.send({"streams": [s.to_json() for s in streams], "cpu_s": cpu})


def _readers_main(
    url: str, token: str, job_id: int, clients: int, after_id: int, pipe: Any
) -> None:
    _event_loop_policy()
    asyncio.run(_readers(url, token, job_id, clients=clients, after_id=after_id, pipe=pipe))


# -- the whole load ---------------------------------------------------------------------------
def run_raw_load(
    *,
    url: str,
    token: str,
    job_id: int,
    sse_clients: int,
    rps: float,
    duration_s: float,
    after_id: int = 0,
) -> dict[str, Any]:
    """The load: ``sse_clients`` readers in a child process, then ``duration_s`` of paced GETs
    here once they are connected; the fields of ``api_load.run_load``."""
    ours, theirs = mp.get_context("spawn").Pipe()
    child = mp.get_context("spawn").Process(
        target=_readers_main,
        args=(url, token, job_id, sse_clients, after_id, theirs),
        name="bench-api-sse",
        daemon=True,
    )
    child.start()
    try:
        if not ours.poll(SSE_READY_TIMEOUT_S + 30.0):
            raise RuntimeError("the SSE readers did not start")
        ours.recv()  # "ready"
        _event_loop_policy()
        doc = asyncio.run(_get_load(url, token, job_id, rps=rps, duration_s=duration_s))
        ours.send("stop")
        readers = ours.recv()
    finally:
        child.join(15.0)
        if child.is_alive():
            child.kill()
    doc["streams"] = readers["streams"]
    doc["sse_process_cpu_s"] = round(readers["cpu_s"], 3)
    doc["cpu_s"] = round(doc["get_process_cpu_s"] + readers["cpu_s"], 3)
    return doc


async def _get_load(
    url: str, token: str, job_id: int, *, rps: float, duration_s: float
) -> dict[str, Any]:
    u = urlsplit(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    request = (
        f"GET /api/v1/jobs/{job_id} HTTP/1.1\r\nHost: {host}:{port}\r\n"
        f"Authorization: Bearer {token}\r\nAccept: application/json\r\n\r\n"
    ).encode()
    getter = _Getter(host=host, port=port, request=request)
    started_mono = time.monotonic()  # CLOCK_MONOTONIC: the same clock in the server's process
    cpu0 = cpu_s()
    sent_s = await getter.run(rps=rps, n=int(duration_s * rps))
    ended_mono = time.monotonic()
    return {
        "client": "raw",
        "requests": len(getter.latencies_ms),
        "sent_s": round(sent_s, 3),
        "started_monotonic": started_mono,
        "ended_monotonic": ended_mono,
        "get_process_cpu_s": round(cpu_s() - cpu0, 3),
        "get_connections_opened": getter.opened,
        "statuses": getter.statuses,
        "latencies_ms": getter.latencies_ms,
        "send_late_ms": getter.send_late_ms,
    }
