"""``octservo bench estop``: how fast the e-stop answers, and halts the hexapod, while a
connection flood holds the server (issue 27's "e-stop within 50 ms p99 under every load").

A real ``octservo serve`` (this checkout's CLI, in a process of its own, on a temporary data
root, the quarter preset at ``ideal`` realism, the trace points of ``estop_trace``) runs a
slow job; a flood (``server.bench.flood``, another process, another loopback address than
the presses') holds ``flood_n`` connections of each kind in turn; while it holds them the
operator presses stop ``presses`` times, alternately on a fresh connection (a console whose
idle ones were closed) and on a kept-alive one (a console's, a LIMS's pool: it did a request
before the flood), a new job for each flood. Each press's answer time is the client's (the
request sent to the answer read); its halt time is from the request sent to the simulated
hexapod told to halt (``SimulatedHexapod.stop`` entered, traced in the server: one clock,
``CLOCK_MONOTONIC``). The cyclic collector's pauses over a press and the audit's write are
traced too, as the load average before and after and the machine."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import httpx

from server.bench.flood import KINDS, FloodKind, flood
from server.bench.live import machine_info

__all__ = ["ATTACKER", "run_bench_estop", "summary"]

#: The flood's source: another address of this host than the presses' (127.0.0.1).
ATTACKER = "127.0.0.2"
REFERENCE_POSE = (4.0, 4.5, 1.0, 0.0, 0.0, 10.0)
NEAR_POSE = (4.3, 4.2, 1.1, 2.0, -1.0, 13.0)
STARTUP_TIMEOUT_S = 60.0
#: Between two presses (a console's operator does not press every millisecond).
PRESS_GAP_S = 0.1
SERVE_BOOT = "from server.bench.estop_trace import main; main()"
#: The loads pressed under: no flood (the job alone: a full collection may still come), then
#: each flood kind.
LOADS: tuple[str, ...] = ("quiet", *KINDS)


@dataclasses.dataclass
class _Serve:
    url: str
    token: str
    process: subprocess.Popen[bytes]
    log_path: Path
    trace_path: Path
    biopsy_id: int = 0

    def client(self) -> httpx.Client:
        auth = {"Authorization": f"Bearer {self.token}"}
        return httpx.Client(base_url=self.url, headers=auth, timeout=120.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _serve(root: Path) -> Iterator[_Serve]:
    """``octservo serve`` over ``root/data`` with the trace points; an operator's token
    issued in the store first (as ``octservo token create``); SIGINT at the end."""
    from server.store import open_database
    from server.store import repository as repo

    data_dir = root / "data"
    data_dir.mkdir(parents=True)
    with open_database(data_dir) as db, db.session() as s:
        token = repo.create_token(s, name="bench-estop", role="operator", actor="octservo-bench")
    port = _free_port()
    trace, log_path = root / "trace.jsonl", root / "serve.log"
    args = [sys.executable, "-c", SERVE_BOOT, str(trace), "serve", "--host", "127.0.0.1"]
    args += ["--port", str(port), "--data-dir", str(data_dir), "--preset", "quarter"]
    args += ["--realism", "ideal", "--no-viser"]
    with open(log_path, "wb") as log:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
    srv = _Serve(f"http://127.0.0.1:{port}", token, process, log_path, trace)
    try:
        _wait_healthy(srv)
        yield srv
    finally:
        process.send_signal(2)
        try:
            process.wait(30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


def _wait_healthy(srv: _Serve) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if srv.process.poll() is not None:
            raise RuntimeError(f"octservo serve exited:\n{srv.log_path.read_text()}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{srv.url}/api/v1/health", timeout=2.0).status_code == 200:
                return
        time.sleep(0.2)
    raise RuntimeError(f"octservo serve did not come up:\n{srv.log_path.read_text()}")


def _ok(r: httpx.Response, status: int) -> Any:
    if r.status_code != status:
        raise RuntimeError(f"{r.request.method} {r.request.url}: {r.status_code} {r.text}")
    return r.json()


def _pose(pose: tuple[float, ...]) -> dict[str, Any]:
    return {"translation_mm": list(pose[:3]), "rotation_deg": list(pose[3:])}


def _reference(c: httpx.Client) -> int:
    """A patient, a sample, its reference biopsy at ``REFERENCE_POSE``: the biopsy's id."""
    patient = _ok(c.post("/api/v1/patients", json={"external_id": "BENCH-ESTOP"}), 201)
    body = {"label": "wing", "kind": "insect"}
    sample = _ok(c.post(f"/api/v1/patients/{patient['id']}/samples", json=body), 201)
    _ok(c.post("/api/v1/sim/placement", json=_pose(REFERENCE_POSE)), 200)
    return int(_ok(c.post(f"/api/v1/samples/{sample['id']}/biopsies"), 201)["id"])


def _wait(what: str, check: Callable[[], Any], *, timeout_s: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if got := check():
            return got
        time.sleep(0.05)
    raise RuntimeError(f"timed out waiting for {what}")


def _running_job(c: httpx.Client, biopsy_id: int) -> int:
    """A slow job (0.5 % of the rotation error per iteration) past its 3rd iteration."""
    _ok(c.post("/api/v1/robot/clear-fault"), 200)
    _ok(c.post("/api/v1/sim/placement", json=_pose(NEAR_POSE)), 200)
    body = {"strategy": "paper", "control_step_s": 0.01, "max_iterations": 1000}
    job = _ok(
        c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body | {"k_diverging": 100}), 202
    )
    _wait(
        "the job's 3rd iteration",
        lambda: c.get(f"/api/v1/jobs/{job['id']}").json()["iteration"] >= 3,
    )
    return int(job["id"])


def _press(c: httpx.Client, *, kept_alive: bool) -> dict[str, Any]:
    t0 = time.monotonic()
    try:
        r = c.post("/api/v1/robot/stop", timeout=10.0)
        status, body = r.status_code, r.json()
    except (httpx.HTTPError, ValueError) as exc:
        status, body = -1, {"error": repr(exc)}
    t1 = time.monotonic()
    return {"kept_alive": kept_alive, "t_send": t0, "t_recv": t1, "status": status, "body": body}


def _flood_presses(
    srv: _Serve, c: httpx.Client, *, kind: str, round_: int, presses: int, flood_n: int
) -> dict[str, Any]:
    """A job, a flood of ``kind`` (``quiet``: none), ``presses`` stops under it; the job's
    end."""
    job_id = _running_job(c, srv.biopsy_id)
    kept = [srv.client() for _ in range(presses)]
    fresh = [srv.client() for _ in range(presses)]
    for k in kept:  # a request before the flood: its connection kept alive, idle
        _ok(k.get("/api/v1/session"), 200)
    load = os.getloadavg()
    done: list[dict[str, Any]] = []
    out = srv.trace_path.parent / f"flood-{round_}-{kind}.json"
    try:
        path = "/api/v1/robot/stop"  # the body kind's POSTs: to the stop's own path
        flooded = (
            flood(
                srv.url, kind=cast(FloodKind, kind), n=flood_n, out=out, source=ATTACKER, path=path
            )
            if kind != "quiet"
            else contextlib.nullcontext(None)
        )
        with flooded as f:
            for i in range(presses):
                kept_alive = (i + round_) % 2 == 1
                done.append(_press((kept if kept_alive else fresh)[i], kept_alive=kept_alive))
                time.sleep(PRESS_GAP_S)
            opened = f.opened if f is not None else 0
    finally:
        for x in (*kept, *fresh):
            x.close()
    ended = _wait(
        "the job's end",
        lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["state"] != "running" and j,
    )
    for p in done:
        p |= {"kind": kind, "round": round_, "load_1min": load[0]}
    first = done[0]["body"].get("stopped_job_id") if done else None
    return {
        "presses": done,
        "opened": opened,
        "job_state": ended["state"],
        "first_stopped_job": first == job_id,
    }


def _events(path: Path) -> list[list[Any]]:
    time.sleep(0.5)  # the trace's writer flushes every 0.3 s
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _traced(p: dict[str, Any], events: list[list[Any]]) -> dict[str, Any]:
    """One press with what the server's trace saw within it."""
    t0, t1 = p["t_send"], p["t_recv"]
    within = [e for e in events if t0 <= e[0] <= t1]
    halts = [e[0] for e in within if e[1] == "halt"]
    gcs = [e for e in events if e[1] == "gc" and e[0] <= t1 and e[0] + e[3]["ms"] / 1e3 >= t0]

    def first_ms(what: str, *, end: bool = False) -> float | None:
        got = [e[0] + (e[3]["ms"] / 1e3 if end else 0.0) for e in within if e[1] == what]
        return (got[0] - t0) * 1e3 if got else None

    return {
        "kind": p["kind"],
        "round": p["round"],
        "connection": "kept-alive" if p["kept_alive"] else "fresh",
        "status": p["status"],
        "answer_ms": (t1 - t0) * 1e3,
        "halt_ms": (halts[0] - t0) * 1e3 if halts else None,
        "audit_ms": sum(e[3]["ms"] for e in within if e[1] == "audit"),
        # the stages, from the request sent: the door read its head (None: the event loop's
        # stop lane answered it), the audit entry on disk, the door's answer made by the app
        "door_ms": first_ms("take"),
        "audit_done_ms": first_ms("audit", end=True),
        "answered_ms": first_ms("answered"),
        "gc_ms": sum(e[3]["ms"] for e in gcs),
        "gc_generations": [e[3]["gen"] for e in gcs],
        "load_1min": p["load_1min"],
    }


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "p50": None, "p95": None, "p99": None, "max": None}
    xs = sorted(values)

    def q(p: float) -> float:  # linear between the order statistics (numpy's default)
        k = (len(xs) - 1) * p
        lo = int(k)
        hi = min(lo + 1, len(xs) - 1)
        return round(xs[lo] + (xs[hi] - xs[lo]) * (k - lo), 2)

    return {"n": len(xs), "p50": q(0.5), "p95": q(0.95), "p99": q(0.99), "max": round(xs[-1], 2)}


def _groups(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Answer and halt times in all, per connection, per kind, per kind and connection."""
    conns: tuple[str | None, ...] = (None, "fresh", "kept-alive")
    picks = [(None, c) for c in conns] + [(k, c) for k in LOADS for c in conns]
    out = {}
    for kind, conn in picks:
        sel = [r for r in rows if kind in (None, r["kind"]) and conn in (None, r["connection"])]
        name = "/".join(x for x in (kind, conn) if x is not None) or "all"
        out[name] = {
            "answer_ms": _quantiles([r["answer_ms"] for r in sel]),
            "halt_ms": _quantiles([r["halt_ms"] for r in sel if r["halt_ms"] is not None]),
            "with_full_gc": sum(1 for r in sel if 2 in r["gc_generations"]),
        }
    return out


#: The stages of a press (``_traced``), each from one instant to the next.
STAGES = (
    ("sent → door", None, "door_ms"),
    ("door → halt", "door_ms", "halt_ms"),
    ("halt → audit on disk", "halt_ms", "audit_done_ms"),
    ("audit → answer made", "audit_done_ms", "answered_ms"),
    ("made → read", "answered_ms", "answer_ms"),
)


def _stages(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Each stage's length over the presses that have both its ends (through the door)."""
    out = {}
    for name, a, b in STAGES:
        ends = [(r[a] if a else 0.0, r[b]) for r in rows]
        out[name] = _quantiles([t1 - t0 for t0, t1 in ends if t0 is not None and t1 is not None])
    return out


def run_bench_estop(
    *, rounds: int, presses: int, flood_n: int, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    """``rounds`` times each load (none, each flood kind), ``presses`` stops under each (see
    the module)."""
    machine_before = machine_info()
    floods: list[dict[str, Any]] = []
    with (
        tempfile.TemporaryDirectory(prefix="octservo-bench-estop-") as tmp,
        _serve(Path(tmp)) as srv,
    ):
        with srv.client() as c:
            srv.biopsy_id = _reference(c)
            for r in range(rounds):
                for kind in LOADS:
                    got = _flood_presses(
                        srv, c, kind=kind, round_=r, presses=presses, flood_n=flood_n
                    )
                    floods.append(got)
                    shown = ", ".join(
                        f"{p['t_recv'] * 1e3 - p['t_send'] * 1e3:.0f}" for p in got["presses"]
                    )
                    progress(
                        f"round {r} {kind}: {got['opened']} held, presses {shown} ms, "
                        f"job {got['job_state']}"
                    )
        events = _events(srv.trace_path)
    rows = [_traced(p, events) for f in floods for p in f["presses"]]
    full_gc = [e[3]["ms"] for e in events if e[1] == "gc" and e[3]["gen"] == 2]
    return {
        "bench": "estop",
        "rounds": rounds,
        "presses_per_flood": presses,
        "flood_connections": flood_n,
        "floods": [{k: v for k, v in f.items() if k != "presses"} for f in floods],
        "all_answered_200": all(r["status"] == 200 for r in rows),
        "every_job_stopped": all(
            f["job_state"] == "stopped" and f["first_stopped_job"] for f in floods
        ),
        "groups": _groups(rows),
        "stages_ms": _stages(rows),
        "full_collections_ms": [round(x, 1) for x in full_gc],
        "presses": rows,
        "machine": machine_before,
        "loadavg_after": list(os.getloadavg()),
    }


def summary(doc: dict[str, Any]) -> str:
    """The table: answer and halt p50/p95/p99/max per kind and connection."""
    lines = [f"{'':22s} {'n':>3s}  answer ms p50/p95/p99/max    halt ms p50/p95/p99/max   full GC"]
    for name, g in doc["groups"].items():
        a, h = g["answer_ms"], g["halt_ms"]

        def four(d: dict[str, Any]) -> str:
            return "/".join(
                "-" if d[k] is None else f"{d[k]:.0f}" for k in ("p50", "p95", "p99", "max")
            )

        lines.append(f"{name:22s} {a['n']:3d}  {four(a):28s} {four(h):26s} {g['with_full_gc']}")
    stages = doc.get("stages_ms", {})
    lines.append(
        "stages ms p50/p99/max: "
        + "; ".join(
            f"{k} {v['p50']:.0f}/{v['p99']:.0f}/{v['max']:.0f}" for k, v in stages.items() if v["n"]
        )
    )
    lines.append(
        f"all 200: {doc['all_answered_200']}; every job stopped: {doc['every_job_stopped']}; "
        f"full collections {doc['full_collections_ms']} ms; load average before "
        f"{doc['machine']['loadavg']}, after {doc['loadavg_after']}"
    )
    return "\n".join(lines)
