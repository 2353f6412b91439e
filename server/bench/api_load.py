"""The load of ``octservo bench api``, run in its own process (``python -m server.bench.api_load``)
so that it does not share the server's interpreter: SSE clients following one job and a paced
stream of ``GET /api/v1/jobs/{id}`` requests. It prints one JSON document on stdout.

Two clients: ``raw`` (the default, ``server.bench.api_load_raw``: raw asyncio streams, the SSE
readers in a process of their own) and ``threads`` (below: httpx, a thread per SSE stream and
16 for the GETs), kept as a second opinion from another HTTP stack; at 100 streams and
200 GET/s on 2 cores the threads starve and their GETs go out late (counted as latency).

Each SSE client counts the events it got and the gaps in their ids (ids of one job are
consecutive: see ``server.services.events``); it starts after ``--after-id`` (0: from the job's
first event) and a reconnect resumes with ``Last-Event-ID`` and counts too. The GETs are
open-loop: request ``i`` is due at ``t0 + i / rps`` whatever the earlier ones took, so a slow
server shows up as latency, not as a lower rate. The process reports the CPU it spent within
its window (``cpu_s``): on a small machine the load takes a share of the cores too.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx

from server.bench.api_load_raw import run_raw_load
from server.bench.live import parse_sse

#: The load clients (``--client``).
CLIENTS = ("raw", "threads")


def _sse_client(
    url: str, token: str, job_id: int, *, after_id: int, stop: threading.Event, out: dict[str, Any]
) -> None:
    """Follow the job's events until ``stop`` or its terminal event; record ids and gaps."""
    last_id = after_id
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=headers, timeout=httpx.Timeout(10.0, read=5.0)) as c:
        while not stop.is_set():
            h = {"Last-Event-ID": str(last_id)} if last_id else {}
            try:
                with c.stream("GET", f"/api/v1/jobs/{job_id}/events", headers=h) as r:
                    if r.status_code != 200:
                        out["errors"] += 1
                        time.sleep(0.2)
                        continue
                    for ev in parse_sse(r.iter_lines()):
                        if ev["id"] is not None:
                            if last_id and ev["id"] > last_id + 1:
                                out["gaps"] += ev["id"] - last_id - 1
                            last_id = max(last_id, ev["id"])
                        out["events"] += 1
                        if ev["event"] == "iteration":
                            out["last_iteration"] = int(ev["data"]["iteration"])
                        if stop.is_set():
                            return
            except httpx.HTTPError:
                pass
            out["reconnects"] += 1
            time.sleep(0.05)


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_load(
    *,
    url: str,
    token: str,
    job_id: int,
    sse_clients: int,
    rps: float,
    duration_s: float,
    after_id: int = 0,
) -> dict[str, Any]:
    stop = threading.Event()
    streams = [
        {"events": 0, "gaps": 0, "reconnects": 0, "errors": 0, "last_iteration": None}
        for _ in range(sse_clients)
    ]
    threads = [
        threading.Thread(
            target=_sse_client,
            args=(url, token, job_id),
            kwargs={"after_id": after_id, "stop": stop, "out": s},
        )
        for s in streams
    ]
    for t in threads:
        t.start()
    latencies_ms: list[float] = []
    statuses: dict[str, int] = {}
    lock = threading.Lock()
    client = httpx.Client(
        base_url=url,
        headers={"Authorization": f"Bearer {token}"},
        timeout=10.0,
        limits=httpx.Limits(max_connections=32, max_keepalive_connections=32),
    )

    def one(due: float) -> None:
        t = time.perf_counter()
        try:
            code = str(client.get(f"/api/v1/jobs/{job_id}").status_code)
        except httpx.HTTPError as e:
            code = type(e).__name__
        # From when it was due: a request that waited for a free worker waited for the server.
        ms = (time.perf_counter() - min(due, t)) * 1000.0
        with lock:
            latencies_ms.append(ms)
            statuses[code] = statuses.get(code, 0) + 1

    started_mono = time.monotonic()  # CLOCK_MONOTONIC: the same clock in the server's process
    cpu0 = _cpu_s()
    t0 = time.perf_counter()
    n = int(duration_s * rps)
    with ThreadPoolExecutor(max_workers=16) as pool:
        for i in range(n):
            due = t0 + i / rps
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            pool.submit(one, due)
    sent_s = time.perf_counter() - t0
    ended_mono = time.monotonic()
    cpu_s = _cpu_s() - cpu0
    stop.set()
    for t in threads:
        t.join(15.0)
    client.close()
    return {
        "client": "threads",
        "requests": len(latencies_ms),
        "sent_s": round(sent_s, 3),
        "started_monotonic": started_mono,
        "ended_monotonic": ended_mono,
        "cpu_s": round(cpu_s, 3),
        "statuses": statuses,
        "latencies_ms": latencies_ms,
        "streams": streams,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--url", required=True)
    p.add_argument("--job-id", type=int, required=True)
    p.add_argument("--sse-clients", type=int, default=20)
    p.add_argument("--rps", type=float, default=50.0)
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--after-id", type=int, default=0, help="SSE: resume after this event id")
    p.add_argument("--client", choices=CLIENTS, default="raw", help="see the module docstring")
    args = p.parse_args(argv)
    token = sys.stdin.readline().strip()  # not on the command line: ps shows that to everyone
    doc = (run_raw_load if args.client == "raw" else run_load)(
        url=args.url,
        token=token,
        job_id=args.job_id,
        sse_clients=args.sse_clients,
        rps=args.rps,
        duration_s=args.duration_s,
        after_id=args.after_id,
    )
    json.dump(doc, sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
