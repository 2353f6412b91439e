"""``octservo bench estop`` end to end, small: a real ``serve``, two presses (one on a fresh
connection, one kept alive) with no flood and under one tiny flood of each kind. Timing is
not asserted (a benchmark's figure); what must hold on any machine is: every press answered
200, each job ended ``stopped`` by its first press, each halt traced within its press, its
stages in their order (the door, the halt, the audit on disk, the answer made), the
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
        # the stages in their order: the door read it, halted, audit on disk, answer made
        # (a stop the door left to the event loop has no door stages: allowed, not expected)
        stages = [p["door_ms"], p["halt_ms"], p["audit_done_ms"], p["answered_ms"]]
        stages = [x for x in stages if x is not None]
        assert stages == sorted(stages) and stages[-1] <= p["answer_ms"], p
        door = p["door_ms"] is not None
        assert p["audit_done_ms"] is not None and door == (p["answered_ms"] is not None), p
    groups = doc["groups"]
    for name in ("all", "fresh", "kept-alive", *LOADS, *(f"{k}/fresh" for k in LOADS)):
        a = groups[name]["answer_ms"]
        assert a["n"] > 0 and a["p50"] <= a["p95"] <= a["p99"] <= a["max"], (name, a)
        assert groups[name]["halt_ms"]["n"] == a["n"]
    assert groups["all"]["answer_ms"]["n"] == len(presses)
    assert doc["machine"]["cpus"] and len(doc["loadavg_after"]) == 3
    assert doc["stages_ms"]["halt → audit on disk"]["n"] == len(presses), doc["stages_ms"]
    assert "idle/kept-alive" in summary(doc) and "halt → audit on disk" in summary(doc)
    json.dumps(doc)  # --json writes it
