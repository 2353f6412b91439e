"""``octservo bench estop`` end to end, small: a real ``serve``, two presses (one on a fresh
connection, one kept alive) with no flood and under one tiny flood of each kind. Timing is
not asserted (a benchmark's figure); what must hold on any machine is: every press answered
200, each job ended ``stopped`` by its first press, each halt traced within its press, the
report's fields there."""

from __future__ import annotations

import json

from server.bench.estop import LOADS, run_bench_estop, summary


def test_bench_estop_presses_under_each_flood_and_reports_answer_and_halt() -> None:
    doc = run_bench_estop(rounds=1, presses=2, flood_n=20, progress=lambda m: None)
    assert doc["all_answered_200"] and doc["every_job_stopped"], doc["floods"]
    assert [f["opened"] for f in doc["floods"]] == [0] + [20] * (len(LOADS) - 1)
    presses = doc["presses"]
    assert len(presses) == 2 * len(LOADS)
    assert {p["connection"] for p in presses} == {"fresh", "kept-alive"}
    for p in presses:  # the hexapod told to halt after the press was sent, before its answer
        assert p["status"] == 200 and p["halt_ms"] is not None
        assert 0 <= p["halt_ms"] <= p["answer_ms"] and p["audit_ms"] > 0
    groups = doc["groups"]
    for name in ("all", "fresh", "kept-alive", *LOADS, *(f"{k}/fresh" for k in LOADS)):
        a = groups[name]["answer_ms"]
        assert a["n"] > 0 and a["p50"] <= a["p95"] <= a["p99"] <= a["max"], (name, a)
        assert groups[name]["halt_ms"]["n"] == a["n"]
    assert groups["all"]["answer_ms"]["n"] == len(presses)
    assert doc["machine"]["cpus"] and len(doc["loadavg_after"]) == 3
    assert "idle/kept-alive" in summary(doc)
    json.dumps(doc)  # --json writes it
