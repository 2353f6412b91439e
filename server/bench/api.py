"""``octservo bench api``: does the server stay fast while it is watched?

One repositioning runs on the simulated rig (slow gains, so that it keeps iterating), alone
(baseline phases) and while another process (``server.bench.api_load``) follows it with SSE
clients and polls ``GET /api/v1/jobs/{id}`` at a fixed rate (load phases). Reported: the
requests' latency percentiles, SSE events dropped (gaps in the event ids a client received),
the loop's median period with and without the load, and the server's resident memory (the
bench process: the app runs in it, on a real uvicorn server on loopback; the load runs in its
own process).

The loop's period is the wall time between consecutive iterations (their ``time_s``, the
loop's ``perf_counter``; not the rig clock), of the iterations whose events arrived within a
phase. Phases alternate, ``B L B L … L B`` (``rounds`` load phases, each between two
baseline phases), and each load phase is compared with the mean of the two baselines beside
it: on a shared machine other work comes and goes over a run, and one baseline followed by
one load phase would measure that drift as much as the load. The change reported is the
median over the rounds, with each round's figure beside it (their spread is the measure's
noise). Each load phase is a fresh load process whose SSE clients follow the live events
(they resume from the newest event id, as a console reconnecting would); the CPU it and the
server's event loop spent are reported too, and the servo thread's own CPU per iteration,
so that a slower loop can be told apart: more work in the loop's thread, or waits (for the
GIL, or for a core taken by the load on a small machine).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.api_monitor import LoopLag, Monitor, Phase, run_phase
from server.bench.live import HttpStack, expect, live_app, machine_info, peak_rss_mb
from server.bench.soak import REFERENCE_POSE, placement_body, prepare_reference

#: The targets: issue 27's p99 (issue 11 asked 50 ms at 20 streams and 50 GET/s), issue 11's
#: loop period and memory.
TARGET_P99_MS = 20.0
TARGET_PERIOD_CHANGE_PCT = 5.0
TARGET_PEAK_RSS_MB = 2048.0
#: Where the sample is put back: 1.5 mm and 8° from the reference, so a slow job has far to go.
OFFSET_POSE = (1.5, -1.0, 0.0, 0.0, 0.0, 8.0)
#: λΔt = 0.005: 0.5 % of the error a step (a halving in ~139 steps), so the job keeps going
#: (the paper's strategy: the fast one steps dead-beat whatever the gains). A step that small
#: is within the estimates' scatter, so growing error norms in a row are noise here: 100 of
#: them (as tests/api/test_sse_client.py's slow job), not the default 5, fail the job.
SLOW_GAINS = {
    "strategy": "paper",
    "lambda_t": 0.1,
    "lambda_r": 0.1,
    "control_step_s": 0.05,
    "k_diverging": 100,
}


def _load(
    url: str,
    token: str,
    job_id: int,
    *,
    sse: int,
    rps: float,
    seconds: float,
    after_id: int,
    client: str,
) -> Any:
    cmd = [
        sys.executable, "-m", "server.bench.api_load", "--url", url, "--job-id", str(job_id),
        "--sse-clients", str(sse), "--rps", str(rps), "--duration-s", str(seconds),
        "--after-id", str(after_id), "--client", client,
    ]  # fmt: skip
    proc = subprocess.run(
        cmd, input=token + "\n", capture_output=True, text=True, timeout=seconds + 120
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the load process failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


def run_bench_api(
    *,
    preset: str = "full",
    sse_clients: int = 20,
    rps: float = 50.0,
    baseline_s: float = 20.0,
    load_s: float = 30.0,
    rounds: int = 3,
    iterations: int = 0,
    seed: int = 0,
    realtime: bool = False,
    client: str = "raw",
    http: HttpStack = "httptools",
    progress: Callable[[str], None] = lambda _m: None,
) -> dict[str, Any]:
    """Run the benchmark; see the module docstring. ``baseline_s`` and ``load_s``: the job
    alone and under the load in all, in ``rounds + 1`` baseline and ``rounds`` load phases.
    ``iterations`` > 0 keeps the job running to that many iterations afterwards and reports
    the RSS growth over them. ``realtime``: the simulated rig takes its scans' and moves' time
    in real time, as a real rig (its loop then waits on the rig, not on the CPU); else it runs
    as fast as the simulator renders, which competes with the load for the cores. ``client``:
    the load's client (``server.bench.api_load``: ``raw`` or ``threads``). ``http``: the
    server's HTTP stack (``live_app``: uvicorn's httptools, or ``serve``'s own)."""
    if rounds < 1:
        raise ValueError("rounds must be at least 1")
    with (
        tempfile.TemporaryDirectory(prefix="octservo-bench-api-") as tmp,
        live_app(
            Path(tmp) / "data", preset=preset, seed=seed, realtime=realtime, http=http
        ) as live,
    ):
        clients = {r: live.client(r) for r in live.tokens}
        try:
            biopsy_id, _ = prepare_reference(live, clients)
            operator = clients["operator"]
            pose = np.add(REFERENCE_POSE, OFFSET_POSE)
            expect(operator.post("/api/v1/sim/placement", json=placement_body(pose)), 200)
            body = {**SLOW_GAINS, "max_iterations": max(1000, iterations + 10)}
            r = operator.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
            job_id = int(expect(r, 202)["id"])
            monitor = Monitor(live.url, live.tokens["viewer"], job_id)
            lag = LoopLag(live.app.state.ctx.events.loop)
            try:
                warm = 5
                monitor.wait_iterations(warm, timeout_s=300)
                phases: list[Phase] = []
                base_each, load_each = baseline_s / (rounds + 1), load_s / rounds
                token = live.tokens["viewer"]

                def base() -> None:
                    time.sleep(base_each)

                def load() -> dict[str, Any]:
                    return _load(
                        live.url, token, job_id, sse=sse_clients, rps=rps, seconds=load_each,
                        after_id=monitor.last_id, client=client,
                    )  # fmt: skip

                progress(
                    f"warm after {warm} iterations; {rounds} rounds of {base_each:.1f} s alone "
                    f"and {load_each:.1f} s under the load, then {base_each:.1f} s alone"
                )
                for i in range(rounds):
                    phases.append(run_phase("baseline", base))
                    progress(f"round {i + 1}: load")
                    phases.append(run_phase("load", load))
                    _still_running(monitor)
                phases.append(run_phase("baseline", base))
                _still_running(monitor)
                if iterations:
                    monitor.wait_iterations(iterations, timeout_s=iterations * 10.0)
                operator.post(f"/api/v1/jobs/{job_id}/stop", json={})
            finally:
                monitor.close()
                lag.close()
        finally:
            for c in clients.values():
                c.close()
    return _report(
        preset=preset,
        realtime=realtime,
        client=client,
        http=http,
        sse_clients=sse_clients,
        rps=rps,
        phases=phases,
        monitor=monitor,
        lag=lag,
    )


def _still_running(monitor: Monitor) -> None:
    """The phases measure a running job: one that ended would stream nothing (its clients
    replay it and reconnect), and its figures would be of something else."""
    if monitor.terminal is not None:
        end = monitor.terminal
        raise RuntimeError(
            f"the job ended ({end.get('state')}: {end.get('reason')}) before the bench's "
            "phases did; shorten them (--baseline-s, --load-s)"
        )


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def _pct(a: float, b: float) -> float:
    return (a / b - 1.0) * 100.0


def _cpu_fields(phases: list[Phase], monitor: Monitor, kind: str) -> dict[str, Any]:
    """The servo thread's CPU per iteration (the mean: the clock ticks are 10 ms) and the event
    loop's share of a core, over the iterations of the phases of ``kind``."""
    pairs = [ab for p in phases if p.kind == kind for ab in monitor.inside(p.start, p.end)]
    servo = [
        (b.servo_cpu_s - a.servo_cpu_s) * 1000.0
        for a, b in pairs
        if a.servo_cpu_s is not None and b.servo_cpu_s is not None
    ]
    loop = [
        (b.loop_cpu_s - a.loop_cpu_s, b.arrived - a.arrived)
        for a, b in pairs
        if a.loop_cpu_s is not None and b.loop_cpu_s is not None
    ]
    loop_s, seconds = sum(c for c, _ in loop), sum(t for _, t in loop)
    return {
        f"servo_cpu_ms_per_iteration_{kind}": round(float(np.mean(servo)), 1) if servo else None,
        f"event_loop_cpu_pct_{kind}": round(loop_s * 100.0 / seconds, 1) if seconds else None,
    }


def _lag(phases: Iterable[Phase], lag: LoopLag) -> dict[str, float | None]:
    ms = [v for p in phases for v in lag.inside(p.start, p.end)]
    return {**_percentiles(ms), "max_ms": round(max(ms), 2) if ms else None}


def _percentiles(values: list[float], prefix: str = "") -> dict[str, float | None]:
    a = np.asarray(values, dtype=float)
    return {
        f"{prefix}p{q}_ms": round(float(np.percentile(a, q)), 2) if a.size else None
        for q in (50, 90, 95, 99)
    }


def _report(
    *,
    preset: str,
    realtime: bool,
    client: str,
    http: str,
    sse_clients: int,
    rps: float,
    phases: list[Phase],
    monitor: Monitor,
    lag: LoopLag,
) -> dict[str, Any]:
    done = phases
    rss = [r.rss_mb for r in monitor.rows]
    loads = [p.load for p in done if p.load is not None]
    lat = np.asarray([ms for d in loads for ms in d["latencies_ms"]], dtype=float)
    pct = _percentiles(list(lat))
    # How late the load sent its GETs (the raw client says): its own share of the latency.
    late = [ms for d in loads for ms in d.get("send_late_ms", [])]
    streams = [s for d in loads for s in d["streams"]]
    dropped = int(sum(s["gaps"] for s in streams))
    statuses: dict[str, int] = {}
    for d in loads:
        for code, k in d["statuses"].items():
            statuses[code] = statuses.get(code, 0) + k
    periods = [monitor.periods_ms(p.start, p.end) for p in done]
    base_ms = [
        ms for p, per in zip(done, periods, strict=True) if p.kind == "baseline" for ms in per
    ]
    loaded_ms = [ms for p, per in zip(done, periods, strict=True) if p.kind == "load" for ms in per]
    # Each load phase (odd index) against the mean of the baselines on either side.
    rounds_pct = [
        _pct(_median(periods[i]), (_median(periods[i - 1]) + _median(periods[i + 1])) / 2.0)
        for i in range(1, len(done) - 1, 2)
    ]
    change = _median(rounds_pct)
    after_warm = rss[min(50, len(rss) - 1)] if rss else float("nan")
    load_cpu = sum(d.get("cpu_s", 0.0) for d in loads)
    load_seconds = sum(d["ended_monotonic"] - d["started_monotonic"] for d in loads)
    doc: dict[str, Any] = {
        "bench": "api",
        "preset": preset,
        "realtime": realtime,
        "load_client": client,
        "server_http": http,
        "sse_clients": sse_clients,
        "requests_per_s": rps,
        "requests": int(lat.size),
        "statuses": statuses,
        **pct,
        "max_ms": round(float(lat.max()), 2),
        "latency_phases_ms": [_percentiles(d["latencies_ms"]) for d in loads],
        **(_percentiles(late, "send_late_") if late else {}),
        "sse_events_received": int(sum(s["events"] for s in streams)),
        "sse_events_dropped": dropped,
        "sse_reconnects": int(sum(s["reconnects"] for s in streams)),
        "loop_period_baseline_ms": round(_median(base_ms), 2),
        "loop_period_loaded_ms": round(_median(loaded_ms), 2),
        "loop_period_change_pct": round(change, 2),
        "loop_period_change_pct_rounds": [round(c, 2) for c in rounds_pct],
        "loop_period_change_pct_pooled": round(_pct(_median(loaded_ms), _median(base_ms)), 2),
        "loop_period_phases_ms": [
            {"phase": p.kind, "median_ms": round(_median(per), 1), "iterations": len(per)}
            for p, per in zip(done, periods, strict=True)
        ],
        "loop_iterations_baseline": len(base_ms),
        "loop_iterations_loaded": len(loaded_ms),
        **_cpu_fields(done, monitor, "baseline"),
        **_cpu_fields(done, monitor, "load"),
        "event_loop_lag_ms": {
            kind: _lag((p for p in done if p.kind == kind), lag) for kind in ("baseline", "load")
        },
        "load_process_cpu_pct": round(load_cpu * 100.0 / load_seconds, 1) if loads else None,
        "iterations": monitor.iterations,
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "rss_growth_mb": round(rss[-1] - after_warm, 1) if rss else None,
        "machine": machine_info(),
    }
    doc["ok"] = bool(
        doc["p99_ms"] <= TARGET_P99_MS
        and dropped == 0
        and abs(change) <= TARGET_PERIOD_CHANGE_PCT
        and doc["peak_rss_mb"] <= TARGET_PEAK_RSS_MB
        and set(statuses) == {"200"}
    )
    return doc


def summary(doc: dict[str, Any]) -> str:
    """The report in a few lines: the latency per load phase, the events, the loop's period
    and what ran it (the client, the machine's load)."""
    ms = "p50 {p50_ms} / p95 {p95_ms} / p99 {p99_ms} ms"
    lines = [
        f"bench api: {doc['sse_clients']} SSE clients, {doc['requests_per_s']:g} GET/s, "
        f"client {doc['load_client']}, server HTTP {doc['server_http']}, "
        f"realtime {doc['realtime']}, preset {doc['preset']}",
        *(
            f"  load phase {i + 1}: " + ms.format(**p)
            for i, p in enumerate(doc["latency_phases_ms"])
        ),
        f"  all GETs ({doc['requests']}, {doc['statuses']}): "
        + ms.format(**doc)
        + f", max {doc['max_ms']} ms (target p99 <= {TARGET_P99_MS:g} ms)",
    ]
    if "send_late_p99_ms" in doc:
        lines.append(
            f"  the client's own lateness (sent after due): p50 {doc['send_late_p50_ms']} / "
            f"p99 {doc['send_late_p99_ms']} ms; load process CPU {doc['load_process_cpu_pct']} %"
        )
    lag = doc["event_loop_lag_ms"]
    lines.append(
        f"  the server's event loop, late from a 5 ms sleep: p99 {lag['load']['p99_ms']}, max "
        f"{lag['load']['max_ms']} ms under the load; p99 {lag['baseline']['p99_ms']} ms alone"
    )
    lines += [
        f"  SSE: {doc['sse_events_received']} events received, {doc['sse_events_dropped']} "
        f"dropped, {doc['sse_reconnects']} reconnects",
        f"  loop period: {doc['loop_period_baseline_ms']} ms alone, "
        f"{doc['loop_period_loaded_ms']} ms loaded: {doc['loop_period_change_pct']:+} % "
        f"(rounds {doc['loop_period_change_pct_rounds']}; target within "
        f"{TARGET_PERIOD_CHANGE_PCT:g} %)",
        f"  peak RSS {doc['peak_rss_mb']} MB; load average {doc['machine'].get('loadavg')}; "
        f"ok {doc['ok']}",
    ]
    return "\n".join(lines)
