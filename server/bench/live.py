"""Harness of the API benchmarks: the app on a real uvicorn server on loopback in this
process (so a benchmark can still read the simulator's truth), the client side of a job's
event stream, and this process's memory and machine."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import httpx

ROLES = ("viewer", "lims", "operator")
TERMINAL = frozenset({"converged", "settled", "failed", "stopped", "interrupted"})
#: The HTTP stacks a live app may run on (``live_app``'s ``http``).
HttpStack = Literal["httptools", "serve"]
#: ``octservo serve``'s uvicorn keywords (``server.cli.serve.UVICORN_LIMITS``; a layer above).
SERVE_UVICORN = {"h11_max_incomplete_event_size": 64 * 1024, "timeout_keep_alive": 5}
#: A running job sends an event per iteration: this long without one, the stream is reopened.
SSE_READ_TIMEOUT_S = 30.0


# -- memory and machine -------------------------------------------------------------------
def _proc_status_mb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return None


def rss_mb() -> float:
    """This process's resident set now (Linux), else its peak (``getrusage``): the app, its
    server and the benchmark's client together."""
    now = _proc_status_mb("VmRSS")
    return now if now is not None else peak_rss_mb()


def peak_rss_mb() -> float:
    """This process's peak resident set (``VmHWM``, else ``getrusage``)."""
    peak = _proc_status_mb("VmHWM")
    if peak is not None:
        return peak
    import resource

    scale = 1.0 if sys.platform == "darwin" else 1024.0  # bytes on macOS, kB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 1024.0**2


def machine_info() -> dict[str, Any]:
    cpu = platform.processor()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem_gib = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        mem_gib = round(int(Path("/proc/meminfo").read_text().split()[1]) / 1024**2, 1)
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "memory_gib": mem_gib,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


# -- the app on loopback ------------------------------------------------------------------
class ApiError(RuntimeError):
    """The API did not answer as a step needed (not a verdict on the servo)."""


@dataclasses.dataclass
class LiveApp:
    """The app on a uvicorn server in this process, a token per role."""

    url: str
    app: Any
    tokens: dict[str, str]

    def client(self, role: str) -> httpx.Client:
        return httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {self.tokens[role]}"},
            timeout=httpx.Timeout(60.0),
        )


@contextlib.contextmanager
def live_app(
    data_dir: Path,
    *,
    preset: str,
    seed: int,
    realism: str = "ideal",
    realtime: bool = False,
    http: HttpStack = "httptools",
) -> Iterator[LiveApp]:
    """``create_app`` over ``data_dir`` (simulated rig, no viser) on a free loopback port,
    served by uvicorn in a thread, with a token per role issued in the store first (as
    ``octservo token create`` would); shut down, lifespan and all, on exit. ``realism``:
    ``ideal``, where the soak's verdicts and the API benchmark's figures were measured (the
    soak repositions with the paper's defaults, which at ``rig`` stall above their 0.02°
    on the quarter grid), not ``serve``'s default ``rig``. ``realtime``: the simulated rig
    paced as a real one (``Settings.realtime``). ``http``: ``httptools`` (uvicorn's default
    where it is installed), or ``serve``: the protocol and limits ``octservo serve`` runs
    (``BoundedH11Protocol`` over h11, its connection caps and keep-alive, the stop door
    accepting the port: ``server/api/stop_door.py``)."""
    import uvicorn

    from server.api.app import create_app
    from server.api.connections import DEFAULT_LIMITS, bounded_h11
    from server.api.door_server import DoorServer
    from server.services.settings import Settings
    from server.store import open_database
    from server.store import repository as repo

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))  # handed to uvicorn bound: no race for a free port
    port = int(sock.getsockname()[1])
    settings = Settings(
        data_dir=data_dir,
        preset=preset,
        realism=realism,
        seed=seed,
        viser_port=None,
        port=port,
        realtime=realtime,
    )
    with open_database(data_dir) as db, db.session() as s:
        tokens = {
            r: repo.create_token(s, name=f"soak-{r}", role=r, actor="octservo-bench") for r in ROLES
        }
    if http == "serve":
        app = create_app(settings, limits=DEFAULT_LIMITS)
        protocol: dict[str, Any] = {"http": bounded_h11(DEFAULT_LIMITS), **SERVE_UVICORN}
    else:
        app, protocol = create_app(settings), {"http": "httptools"}
    config = uvicorn.Config(app, log_level="warning", lifespan="on", **protocol)
    server = DoorServer(config, app=app, freeze=True) if http == "serve" else uvicorn.Server(config)
    thread = threading.Thread(
        target=server.run, kwargs={"sockets": [sock]}, name="soak-uvicorn", daemon=True
    )
    thread.start()
    deadline = time.monotonic() + 60.0
    try:
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise ApiError("the app did not start")
            time.sleep(0.02)
        yield LiveApp(url=f"http://127.0.0.1:{port}", app=app, tokens=tokens)
    finally:
        server.should_exit = True
        thread.join(60.0)
        sock.close()


def parse_sse(lines: Iterator[str]) -> Iterator[dict[str, Any]]:
    """Events (``id`` int or None, ``event``, ``data`` decoded) from SSE lines."""
    current: dict[str, Any] = {}
    for line in lines:
        if line == "":
            if "data" in current:
                current["data"] = json.loads(current["data"])
                current["id"] = int(current["id"]) if "id" in current else None
                yield current
            current = {}
        elif not line.startswith(":"):
            name, _, value = line.partition(":")
            current[name] = value[1:] if value.startswith(" ") else value


@dataclasses.dataclass
class Followed:
    """What a job's event stream said."""

    terminal: dict[str, Any] | None = None
    iterations: set[int] = dataclasses.field(default_factory=set)
    problem: str | None = None
    reconnects: int = 0


def follow_job(client: httpx.Client, job_id: int, *, deadline: float) -> Followed:
    """Read ``/jobs/{id}/events`` to the terminal ``state`` event, reopening the stream with
    ``Last-Event-ID`` when it closes or stays silent, until ``deadline`` (monotonic)."""
    out, last_id = Followed(), 0
    while out.terminal is None and time.monotonic() < deadline:
        headers = {"Last-Event-ID": str(last_id)} if last_id else {}
        read_s = min(SSE_READ_TIMEOUT_S, max(0.1, deadline - time.monotonic()))
        try:
            with client.stream(
                "GET",
                f"/api/v1/jobs/{job_id}/events",
                headers=headers,
                timeout=httpx.Timeout(10.0, read=read_s),
            ) as r:
                if r.status_code != 200:
                    out.problem = f"the event stream answered {r.status_code}"
                    return out
                for ev in parse_sse(r.iter_lines()):
                    last_id = ev["id"] if ev["id"] is not None else last_id
                    data = ev["data"]
                    if ev["event"] == "iteration":
                        out.iterations.add(int(data["iteration"]))
                    elif ev["event"] == "state" and data.get("state") in TERMINAL:
                        out.terminal = data
                        return out
                    elif ev["event"] == "error":
                        out.problem = f"the event stream said: {data.get('detail')}"
                        return out
                    if time.monotonic() > deadline:
                        return out
        except httpx.TimeoutException:
            pass
        out.reconnects += 1
        time.sleep(0.2)  # a stream that closes at once must not spin
    return out


def problem_detail(r: httpx.Response) -> str:
    """A problem's ``detail``, with its field errors' messages (why the gains were refused)."""
    try:
        body = r.json()
    except ValueError:
        return r.text[:200]
    fields = "; ".join(str(e.get("message")) for e in body.get("errors") or [])
    return str(body.get("detail") or r.text[:200]) + (f" ({fields})" if fields else "")


def expect(r: httpx.Response, status: int) -> dict[str, Any]:
    if r.status_code != status:
        raise ApiError(
            f"{r.request.method} {r.request.url.path}: {r.status_code} {problem_detail(r)}"
        )
    return r.json()
