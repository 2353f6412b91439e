"""The watching side of ``octservo bench api`` in the server's process: the job's events as
a monitor saw them (each iteration's loop time, the process's RSS, the servo and event-loop
threads' CPU at its arrival), the bench's phases, and the event loop's lag (how late it runs
a short sleep: its stalls, whatever their cause)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from server.bench.live import parse_sse, rss_mb

#: The lag probe's sleep: 200 samples a second, a cost the loop does not notice.
LAG_SLEEP_S = 0.005


@dataclasses.dataclass(frozen=True)
class Row:
    """An iteration as the monitor saw it."""

    iteration: int
    time_s: float
    """The loop's ``time_s`` (its wall clock since it started)."""
    rss_mb: float
    arrived: float
    """``time.monotonic()`` at the event's arrival."""
    servo_cpu_s: float | None
    loop_cpu_s: float | None


class Monitor:
    """Follows the job's events in this process: each iteration's loop time, our RSS and the
    CPU seconds of the servo loop's thread and of the event loop's at the event's arrival."""

    def __init__(self, url: str, token: str, job_id: int) -> None:
        self.rows: list[Row] = []
        self.last_id = 0
        """The newest event id received (where a load phase's clients resume)."""
        self.terminal: dict[str, Any] | None = None
        self._threads = _thread_id(f"servo-job-{job_id}"), _thread_id("soak-uvicorn")
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(url, token, job_id), name="bench-api-monitor", daemon=True
        )
        self._thread.start()

    def _run(self, url: str, token: str, job_id: int) -> None:
        headers = {"Authorization": f"Bearer {token}"}
        servo, event_loop = self._threads
        with (
            httpx.Client(base_url=url, headers=headers, timeout=httpx.Timeout(10, read=60)) as c,
            c.stream("GET", f"/api/v1/jobs/{job_id}/events") as r,
        ):
            for ev in parse_sse(r.iter_lines()):
                if ev["event"] == "iteration":
                    d = ev["data"]
                    row = Row(
                        iteration=int(d["iteration"]),
                        time_s=float(d["time_s"]),
                        rss_mb=rss_mb(),
                        arrived=time.monotonic(),
                        servo_cpu_s=_thread_cpu_s(servo),
                        loop_cpu_s=_thread_cpu_s(event_loop),
                    )
                    self.rows.append(row)
                elif ev["event"] == "state" and ev["data"].get("state") not in (
                    "queued",
                    "running",
                ):
                    self.terminal = ev["data"]
                    return
                if ev["id"] is not None:
                    self.last_id = max(self.last_id, int(ev["id"]))
                if self._stop.is_set():
                    return

    @property
    def iterations(self) -> int:
        return self.rows[-1].iteration if self.rows else 0

    def wait_iterations(self, n: int, *, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.iterations < n:
            if self.terminal is not None:
                raise RuntimeError(f"the job ended early: {self.terminal.get('reason')}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the job reached {self.iterations} of {n} iterations")
            time.sleep(0.05)

    def inside(self, start_mono: float, end_mono: float) -> list[tuple[Row, Row]]:
        """The iterations whose events arrived between the two times, each with the one
        before it."""
        by_iteration = {r.iteration: r for r in self.rows}
        return [
            (by_iteration[r.iteration - 1], r)
            for r in self.rows
            if start_mono <= r.arrived <= end_mono and r.iteration - 1 in by_iteration
        ]

    def periods_ms(self, start_mono: float, end_mono: float) -> list[float]:
        """Loop periods of the iterations whose events arrived between the two times."""
        return [(b.time_s - a.time_s) * 1000.0 for a, b in self.inside(start_mono, end_mono)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)


def _thread_cpu_s(native_id: int | None) -> float | None:
    """A thread of this process's CPU seconds (user + system; Linux), else None."""
    if native_id is None:
        return None
    try:
        fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _thread_id(prefix: str) -> int | None:
    return next((t.native_id for t in threading.enumerate() if t.name.startswith(prefix)), None)


@dataclasses.dataclass
class Phase:
    """One phase and its window (monotonic; a load phase's: after its start-up, before its
    exit)."""

    kind: str
    start: float
    end: float
    load: dict[str, Any] | None = None


def run_phase(kind: str, body: Callable[[], dict[str, Any] | None]) -> Phase:
    start = time.monotonic()
    load = body()
    end = time.monotonic()
    if load is not None:
        start, end = load["started_monotonic"], load["ended_monotonic"]
    return Phase(kind, start, end, load)


class LoopLag:
    """How late the server's event loop wakes from a ``LAG_SLEEP_S`` sleep, sampled while the
    bench runs: a GET due in a stall waits for it, so its percentiles beside the GETs' say
    how much of their latency is the loop's (its own bursts of work, the GIL held by another
    thread, a core taken by another process) rather than the network's or the client's."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.samples: list[tuple[float, float]] = []
        """(``time.monotonic()`` at the wake-up, its lateness in ms)."""
        self._stop = False
        self._future = asyncio.run_coroutine_threadsafe(self._run(), loop)

    async def _run(self) -> None:
        while not self._stop:
            t = time.monotonic()
            await asyncio.sleep(LAG_SLEEP_S)
            now = time.monotonic()
            self.samples.append((now, (now - t - LAG_SLEEP_S) * 1000.0))

    def inside(self, start_mono: float, end_mono: float) -> list[float]:
        return [ms for t, ms in self.samples if start_mono <= t <= end_mono]

    def close(self) -> None:
        self._stop = True
        with contextlib.suppress(Exception):
            self._future.result(5.0)
