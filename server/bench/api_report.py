"""``octservo bench api``'s report (``bench.api``): the requests' latency percentiles, SSE
events dropped, the loop's period alone and under the load per round, the CPU, the event
loop's lag and the memory, judged against the targets; and its summary in a few lines."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from server.bench.api_monitor import LoopLag, Monitor, Phase
from server.bench.live import machine_info, peak_rss_mb

__all__ = [
    "TARGET_P99_MS",
    "TARGET_PEAK_RSS_MB",
    "TARGET_PERIOD_CHANGE_PCT",
    "report_doc",
    "summary",
]

#: The targets: issue 27's p99 (issue 11 asked 50 ms at 20 streams and 50 GET/s), issue 11's
#: loop period and memory.
TARGET_P99_MS = 20.0
TARGET_PERIOD_CHANGE_PCT = 5.0
TARGET_PEAK_RSS_MB = 2048.0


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


def report_doc(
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
    """``run_bench_api``'s report: its settings, the load's latencies and events (``_load_fields``),
    the loop's period (``_period_fields``), the CPU, the lag and the memory."""
    done = phases
    rss = [r.rss_mb for r in monitor.rows]
    loads = [p.load for p in done if p.load is not None]
    after_warm = rss[min(50, len(rss) - 1)] if rss else float("nan")
    load_cpu = sum(d.get("cpu_s", 0.0) for d in loads)
    load_seconds = sum(d["ended_monotonic"] - d["started_monotonic"] for d in loads)
    period, change = _period_fields(done, monitor)
    doc: dict[str, Any] = {
        "bench": "api",
        "preset": preset,
        "realtime": realtime,
        "load_client": client,
        "server_http": http,
        "sse_clients": sse_clients,
        "requests_per_s": rps,
        **_load_fields(loads),
        **period,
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
        and doc["sse_events_dropped"] == 0
        and abs(change) <= TARGET_PERIOD_CHANGE_PCT
        and doc["peak_rss_mb"] <= TARGET_PEAK_RSS_MB
        and set(doc["statuses"]) == {"200"}
    )
    return doc


def _load_fields(loads: list[dict[str, Any]]) -> dict[str, Any]:
    """The load phases' requests (their statuses and latency percentiles, how late the load
    sent them) and its SSE streams' events, dropped and reconnects."""
    lat = np.asarray([ms for d in loads for ms in d["latencies_ms"]], dtype=float)
    # How late the load sent its GETs (the raw client says): its own share of the latency.
    late = [ms for d in loads for ms in d.get("send_late_ms", [])]
    streams = [s for d in loads for s in d["streams"]]
    statuses: dict[str, int] = {}
    for d in loads:
        for code, k in d["statuses"].items():
            statuses[code] = statuses.get(code, 0) + k
    return {
        "requests": int(lat.size),
        "statuses": statuses,
        **_percentiles(list(lat)),
        "max_ms": round(float(lat.max()), 2),
        "latency_phases_ms": [_percentiles(d["latencies_ms"]) for d in loads],
        **(_percentiles(late, "send_late_") if late else {}),
        "sse_events_received": int(sum(s["events"] for s in streams)),
        "sse_events_dropped": int(sum(s["gaps"] for s in streams)),
        "sse_reconnects": int(sum(s["reconnects"] for s in streams)),
    }


def _period_fields(done: list[Phase], monitor: Monitor) -> tuple[dict[str, Any], float]:
    """The loop's median period alone and under the load: pooled, per phase, and the change
    per round (each load phase against the mean of the baselines either side); and the
    rounds' median change (%, unrounded: the target's test)."""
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
    fields = {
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
    }
    return fields, change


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
