"""`octservo bench soak`: the verdict rules on constructed rounds, the plan, and a short soak
through the CLI against the real app (quarter preset, one default and two bad rounds)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.bench import soak as bench_soak
from server.bench.live import Followed
from server.bench.soak import SoakRow, classify, event_store_mismatch, plan_rounds
from server.cli import build_parser, main

TOL_T_MM, TOL_R_DEG = 0.002, 0.02


def ended(state: str = "converged", *, true_error: list[float], **kw: Any) -> SoakRow:
    """A round whose job ended ``state``, its events and store agreeing."""
    base: dict[str, Any] = dict(
        round=0,
        kind="default",
        body={},
        http_status=202,
        job_id=1,
        state=state,
        event_state=state,
        iterations=30,
        tol_t_mm=TOL_T_MM,
        tol_r_deg=TOL_R_DEG,
        true_error=true_error,
    )
    return SoakRow(**(base | kw))


def test_a_converged_job_4x_off_in_truth_is_a_false_success() -> None:
    t4 = [4 * TOL_T_MM, 0.0, 0.0, 0.0, 0.0, 0.0]
    verdict, why = classify(ended(true_error=t4))
    assert verdict == "false-converged"
    assert "8.0 µm" in why  # what it reached, in words
    r4 = [0.0, 0.0, 0.0, 0.0, 0.0, -4 * TOL_R_DEG]
    assert classify(ended(true_error=r4))[0] == "false-converged"
    # Over 3x as a norm though no single axis is: 2 µm x (2, 2, 2) is 6.9 µm.
    assert classify(ended(true_error=[2 * TOL_T_MM] * 3 + [0.0] * 3))[0] == "false-converged"


def test_a_converged_job_2x_off_is_a_success_and_failures_are_never_false_successes() -> None:
    two = [2 * TOL_T_MM, 0.0, 0.0, 0.0, 2 * TOL_R_DEG, 0.0]
    assert classify(ended(true_error=two)) == ("ok", "")
    far = [1.0, 0.0, 0.0, 0.0, 8.0, 0.0]
    assert classify(ended("failed", true_error=far)) == ("ok", "")


def test_a_job_that_did_not_end_or_disagrees_with_its_events_is_lost() -> None:
    still_running = ended("running", true_error=[0.0] * 6, event_state=None)
    assert classify(still_running)[0] == "lost"
    told = ended("failed", true_error=[0.0] * 6, event_state="converged")
    verdict, why = classify(told)
    assert verdict == "lost"
    assert "converged" in why and "failed" in why
    timed_out = ended("running", true_error=[0.0] * 6, mismatch="no terminal state within 9 s")
    assert classify(timed_out) == ("lost", "no terminal state within 9 s")


def test_refusals_of_bad_gains_are_not_lost_but_a_refused_default_or_a_500_is() -> None:
    refused = SoakRow(round=0, kind="unstable", body={}, http_status=422, reason="λΔt ≥ 2")
    assert classify(refused) == ("refused", "λΔt ≥ 2")
    default = SoakRow(round=0, kind="default", body={}, http_status=422, reason="no")
    assert classify(default)[0] == "lost"
    crashed = SoakRow(round=0, kind="pca", body={}, http_status=500, reason="boom")
    assert classify(crashed)[0] == "lost"


def test_the_store_must_agree_with_the_event_stream() -> None:
    job = {"state": "converged", "iteration": 3, "reason": "within tolerance"}
    terminal = {"state": "converged", "iteration": 3, "reason": "within tolerance"}
    assert event_store_mismatch(Followed(terminal, {0, 1, 2}), job, 60) is None
    missing = event_store_mismatch(Followed(terminal, {0, 2}), job, 60)
    assert missing is not None and "2 iteration events for 3" in missing
    ghost = event_store_mismatch(Followed(terminal, {0, 1, 2}), job | {"state": "running"}, 60)
    assert ghost is not None and "still says 'running'" in ghost
    never = event_store_mismatch(Followed(None, {0}), job | {"state": "running"}, 60)
    assert never is not None and "no terminal state within 60 s" in never


def test_the_plan_is_seeded_with_the_stated_share_of_bad_rounds_in_turn() -> None:
    plan = plan_rounds(rounds=100, seed=3, bad_fraction=0.2)
    assert plan == plan_rounds(rounds=100, seed=3, bad_fraction=0.2)
    bad = [p for p in plan if p.kind != "default"]
    assert len(bad) == 20
    assert {p.kind for p in bad} == set(bench_soak.BAD_KINDS)
    assert all(p.body == bench_soak.BAD_KINDS[p.kind] for p in bad)
    assert all(p.body == {} for p in plan if p.kind == "default")
    assert plan != plan_rounds(rounds=100, seed=4, bad_fraction=0.2)
    assert all(p.kind == "default" for p in plan_rounds(rounds=5, seed=0, bad_fraction=0.0))


def test_placements_stay_near_the_reference() -> None:
    rng = np.random.default_rng(0)
    ref = np.asarray(bench_soak.REFERENCE_POSE)
    R_ref = Rotation.from_rotvec(np.deg2rad(ref[3:]))
    for _ in range(200):
        pose = bench_soak.draw_placement(rng, max_offset_mm=1.5, max_rotation_deg=15.0)
        assert np.all(np.abs(pose[:3] - ref[:3]) <= [1.5, 1.5, 0.375])
        turn = Rotation.from_rotvec(np.deg2rad(pose[3:])) * R_ref.inv()
        assert np.rad2deg(turn.magnitude()) <= 15.0 + 1e-9


def test_the_cli_refuses_unknown_bad_kinds_and_keeps_the_other_benchmarks_defaults() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "soak", "--bad-kinds", "pca,nonsense"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "soak", "--rounds", "0"])
    args = build_parser().parse_args(["bench", "soak"])
    assert (args.rounds, args.seed, args.bad_fraction, args.preset) == (100, 0, 0.2, None)


def test_a_short_soak_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Three rounds on the real app: one with the defaults, one `pca` (the paper's method,
    whose "converged" issue 8 found untrue; whatever it ends as, its verdict is recomputed
    here from the row's numbers) and one refused for λΔt ≥ 2."""
    out = tmp_path / "soak.json"
    argv = ["bench", "soak", "--rounds", "3", "--seed", "0", "--bad-fraction", "0.67"]
    rc = main([*argv, "--bad-kinds", "pca,unstable", "--json", str(out)])
    doc = json.loads(out.read_text())
    for key in (
        "rounds", "preset", "seed", "outcomes", "refused", "lost", "false_converged",
        "max_true_error_converged", "rss_mb", "rss_growth_mb", "wall_s", "rig", "machine",
        "jobs",
    ):  # fmt: skip
        assert key in doc, key
    assert set(doc["rss_mb"]) == {"start", "after_warmup", "end", "peak"}
    assert (doc["rounds"], doc["preset"]) == (3, "quarter")
    assert sum(doc["outcomes"].values()) == 3 == len(doc["jobs"])
    assert sorted(j["kind"] for j in doc["jobs"]) == ["default", "pca", "unstable"]
    (refused,) = [j for j in doc["jobs"] if j["kind"] == "unstable"]
    assert refused["http_status"] == 422 and refused["verdict"] == "refused"
    assert doc["refused"] == 1 and doc["outcomes"]["refused"] == 1
    assert doc["lost"] == 0
    for j in doc["jobs"]:
        if j["http_status"] != 202:
            continue
        assert j["state"] == j["event_state"] and j["state"] in bench_soak.TERMINAL
        assert j["event_iterations"] == j["iterations"]
        # The verdict recomputed from the row's numbers: > 3x tolerance in truth.
        n = j["true_error_norm"]
        beyond = n["t_mm"] > 3 * j["tol_t_mm"] or n["r_deg"] > 3 * j["tol_r_deg"]
        expected = "false-converged" if j["state"] == "converged" and beyond else "ok"
        assert j["verdict"] == expected, j
    assert doc["false_converged"] == sum(j["verdict"] == "false-converged" for j in doc["jobs"])
    assert rc == (0 if doc["lost"] == doc["false_converged"] == 0 and doc["memory_flat"] else 1)
    printed = capsys.readouterr().out
    assert "verdict:" in printed and "pca" in printed and "memory: RSS" in printed
