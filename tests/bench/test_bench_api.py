"""``octservo bench api`` end to end, small: a quarter-preset job watched by two SSE clients
and polled at 10 requests/s from another process. Latency is not asserted (a benchmark's
figure, see docs/results.md); what must hold on any machine is asserted: every request answered
200, no SSE event lost, every phase measured (baseline and load alternating, each load phase
between two baselines), the report's fields there."""

from __future__ import annotations

from server.bench.api import run_bench_api


def test_bench_api_reports_latency_drops_and_loop_period() -> None:
    doc = run_bench_api(preset="quarter", sse_clients=2, rps=10.0, baseline_s=2.0, load_s=3.0)
    assert doc["requests"] == 30 and doc["statuses"] == {"200": 30}
    assert doc["load_client"] == "raw"  # the lean client is the default, and the JSON says so
    assert len(doc["latency_phases_ms"]) == 3
    assert 0 <= doc["send_late_p50_ms"] <= doc["send_late_p99_ms"]
    assert doc["sse_events_dropped"] == 0
    # Each client saw about the iterations that ran while it listened (an event per iteration).
    assert doc["sse_events_received"] >= 2 * doc["loop_iterations_loaded"]
    assert doc["loop_iterations_baseline"] > 0 and doc["loop_iterations_loaded"] > 0
    kinds = [p["phase"] for p in doc["loop_period_phases_ms"]]
    assert kinds == ["baseline", "load"] * 3 + ["baseline"]
    assert all(p["iterations"] > 0 for p in doc["loop_period_phases_ms"])
    assert len(doc["loop_period_change_pct_rounds"]) == 3
    assert doc["load_process_cpu_pct"] > 0
    assert 0 < doc["p50_ms"] <= doc["p90_ms"] <= doc["p99_ms"] <= doc["max_ms"]
    lag = doc["event_loop_lag_ms"]  # the server's loop was sampled in both kinds of phase
    assert lag["baseline"]["p50_ms"] is not None and lag["load"]["p50_ms"] is not None
    assert 0 <= lag["load"]["p50_ms"] <= lag["load"]["p99_ms"] <= lag["load"]["max_ms"]
    for key in ("p99_ms", "loop_period_change_pct", "peak_rss_mb", "ok"):
        assert key in doc


def test_the_serve_stack_is_serves() -> None:
    """``--http serve`` runs serve's uvicorn keywords (the bench may not import the CLI)."""
    from server.bench.live import SERVE_UVICORN
    from server.cli.serve import UVICORN_LIMITS

    assert dict(UVICORN_LIMITS) == SERVE_UVICORN
