"""A new user's bad requests get problems a person can act on: a 422's ``detail`` names the
field, what was wrong and what is accepted, without pydantic's internal names; too-large gains
get one answer whatever their size (the rig's bound); an emergency stop says what it did (not
that it stopped a job whose own end came first); ``serve --help`` shows its defaults."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from kits.api_testkit import Api, assert_problem, make_settings, register_and_acquire, running_app
from kits.kinematic import TRIALS, KinematicRig, make_loop

from server.servo import ending as ending_module

ROOT = Path(__file__).resolve().parents[2]
#: What pydantic calls things that a request's author never wrote.
INTERNAL = ("constrained-float", "AdaptiveGainIn", "RepositionRequest", "PatientCreate")


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("words"))) as api:
        api.ids = register_and_acquire(api)  # type: ignore[attr-defined]
        yield api


def _reposition(api: Api, body: Any) -> Any:
    return api.post(f"/api/v1/biopsies/{api.ids['biopsy']}/reposition", role="lims", json=body)  # type: ignore[attr-defined]


def _validation(r: Any) -> dict[str, Any]:
    problem = assert_problem(r, 422)
    assert problem["type"].endswith(":validation"), problem
    for word in INTERNAL:
        assert word not in r.text, (word, r.text)
    return problem


@pytest.mark.parametrize(
    ("body", "said"),
    [
        ({"tol_t_mm": 50}, "body.tol_t_mm: must be ≤ 10 (mm), got 50"),
        ({"tol_t_mm": -1}, "body.tol_t_mm: must be ≥ 0.0002 (mm), got -1"),
        ({"tol_r_deg": 720}, "body.tol_r_deg: must be ≤ 45 (deg), got 720"),
        ({"max_iterations": 0}, "body.max_iterations: must be ≥ 1, got 0"),
        ({"tol_t_mm": "5um"}, "body.tol_t_mm: must be a number (mm), got a string"),
        ({"method": "icp"}, "body.method: must be 'pca' or 'pca+icp'"),
        ({"lambda_t": 300}, "body.lambda_t: must be ≤ 100 (1/s), got 300"),
        ({"lambda_t": {"lambda_0": 1}}, "body.lambda_t.lambda_inf: is required"),
        ({"tol_t": 0.002}, "body.tol_t: is not a field of this request"),
    ],
)
def test_a_validation_detail_says_the_field_the_fault_and_the_accepted_range(
    api: Api, body: dict[str, Any], said: str
) -> None:
    problem = _validation(_reposition(api, body))
    assert said in problem["detail"], problem["detail"]
    assert problem["errors"][0]["message"] in problem["detail"]  # the same words in both


def test_a_gain_of_the_wrong_type_is_told_both_forms_in_words(api: Api) -> None:
    problem = _validation(_reposition(api, {"lambda_t": "fast"}))
    assert [e["field"] for e in problem["errors"]] == ["body.lambda_t"]
    detail = problem["detail"]
    assert "body.lambda_t: must be a number from 0.001 to 100 (1/s)" in detail, detail
    assert "or an adaptive gain object {lambda_0, lambda_inf, lambda_dot_0}" in detail, detail
    assert "fast" not in detail  # a string is never echoed back
    # Both forms still work; a number in a string is no number (issue 22: strict types).
    assert "got the string" in _validation(_reposition(api, {"lambda_t": "2"}))["detail"]
    adaptive = {"lambda_0": 3, "lambda_inf": 1, "lambda_dot_0": 30}
    for ok in ({"lambda_t": adaptive}, {"lambda_t": 2}):
        r = _reposition(api, ok | {"max_iterations": 1, "acquire_followup": False})
        assert r.status_code == 202, r.text
        assert api.ctx.runner.wait(r.json()["id"], 60)


@pytest.mark.parametrize(
    ("path", "body", "said"),
    [
        ("/api/v1/patients", {"external_id": ""}, "body.external_id: must not be empty"),
        (
            "/api/v1/patients",
            {"external_id": "P" * 129},
            "body.external_id: must be at most 128 characters long, got a string of 129",
        ),
        ("/api/v1/patients", [1, 2], "body: must be a JSON object, got a list of 2 items"),
        ("/api/v1/patients", {"external_id": 123}, "body.external_id: must be a string, got 123"),
    ],
)
def test_text_limits_count_characters(api: Api, path: str, body: Any, said: str) -> None:
    problem = _validation(api.post(path, role="lims", json=body))
    assert said in problem["detail"], problem["detail"]
    if isinstance(body, dict):
        assert "item" not in problem["detail"]  # a string's length is in characters


def test_notes_too_long_count_characters(api: Api) -> None:
    path = f"/api/v1/samples/{api.ids['sample']}"  # type: ignore[attr-defined]
    r = api.request("PATCH", path, role="lims", json={"notes": "n" * 2001})
    problem = _validation(r)
    assert "body.notes: must be at most 2000 characters long" in problem["detail"]
    assert "item" not in problem["detail"]


def test_a_query_number_is_echoed_a_body_string_is_not(api: Api) -> None:
    problem = _validation(api.get("/api/v1/patients?limit=100000", role="lims"))
    assert "query.limit: must be ≤ 1000, got 100000" in problem["detail"], problem["detail"]
    problem = _validation(api.post("/api/v1/patients", role="lims", json={"external_id": "a b"}))
    assert "body.external_id: must match the pattern" in problem["detail"]
    assert "a b" not in problem["detail"]


def test_many_errors_are_summed_up_not_all_spelled_out(api: Api) -> None:
    body = {"tol_t_mm": 50, "tol_r_deg": 720, "max_iterations": 0, "k_converged": 0, "x": 1}
    problem = _validation(_reposition(api, body))
    assert len(problem["errors"]) == 5
    assert problem["detail"].count("must be") == 3
    assert problem["detail"].endswith("; and 2 more (see errors)"), problem["detail"]


@pytest.mark.parametrize(
    "body",
    [{"lambda_t": 1.9, "control_step_s": 1}, {"lambda_t": 3, "control_step_s": 1}],
    ids=["λΔt=1.9", "λΔt=3"],
)
def test_too_large_gains_get_one_answer_with_the_rigs_bound(api: Api, body: dict) -> None:
    problem = assert_problem(_reposition(api, body), 422)
    assert problem["type"].endswith(":unstable-gains"), problem
    detail = problem["detail"]
    assert f">= {api.ctx.rig.safety.max_gain_step:.3g}" in detail, detail
    assert "1.8" in detail and ">= 2 " not in detail, detail
    assert "use smaller gains or a shorter control_step_s" in detail


# -- the emergency stop against a job's own end --------------------------------------------


def test_a_loop_that_had_ended_is_not_said_to_be_stopped() -> None:
    rig = KinematicRig(TRIALS[2]["initial_pose"])
    loop = make_loop(rig, TRIALS[2]["reference_pose"], lambda_t=3.0, lambda_r=0.52)
    assert loop.run().state == "converged"
    assert loop.stop("emergency stop", emergency=True) is False  # it did not end the job
    assert rig.hexapod.fault is not None  # but the robot is halted all the same
    assert loop.state == "converged"


@pytest.mark.parametrize("emergency", [True, False])
def test_a_stop_that_wins_the_race_ends_the_job_stopped_without_a_follow_up(
    emergency: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stop comes after the loop's last look at it, before it ends converged: the stop
    answered that it stopped the job, so the job ends ``stopped``, not ``converged``, and
    takes no follow-up scan (an orderly stop once let it take one and end converged)."""
    rig = KinematicRig(TRIALS[2]["initial_pose"])
    loop = make_loop(rig, TRIALS[2]["reference_pose"], lambda_t=3.0, lambda_r=0.52)
    reached: list[bool] = []
    words = ending_module.change_words  # called between the stop check and the converged end

    def stop_then_words(quality: Any) -> Any:
        if not reached:
            reached.append(loop.stop("stopped by op", emergency=emergency))
        return words(quality)

    monkeypatch.setattr(ending_module, "change_words", stop_then_words)
    loop.params = dataclasses.replace(loop.params, acquire_followup=True)
    result = loop.run()
    assert reached == [True]
    assert result.state == "stopped"
    assert result.reason.startswith("stopped by op (as it converged")
    assert result.followup_volume is None
    assert rig.acquired == len(result.records)  # no scan after the stop
    assert (rig.hexapod.fault is not None) == emergency


def test_an_emergency_stop_after_the_jobs_end_says_no_job_was_running(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The job's loop has converged; the runner still holds it (recording its end) when the
    stop comes: the robot is halted, and the answer and the audit say the job had ended."""
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        runner = api.ctx.runner
        ended, release = threading.Event(), threading.Event()
        finish = runner._finish

        def held_finish(active: Any, result: Any) -> Any:
            ended.set()
            release.wait(60)
            return finish(active, result)

        monkeypatch.setattr(runner, "_finish", held_finish)
        body = {"method": "pca", "strategy": "paper", "k_converged": 1, "acquire_followup": False}
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        try:
            assert ended.wait(60)
            assert runner.active is not None and runner.active.loop.state == "converged"
            r = api.post("/api/v1/robot/stop", role="operator")
        finally:
            release.set()
        assert r.status_code == 200, r.text
        stop = r.json()
        assert stop["stopped_job_id"] is None
        assert stop["fault"] is not None
        assert f"no job was running (job {job_id} had just converged)" in stop["message"]
        assert "the robot is halted" in stop["message"] and "clear-fault" in stop["message"]
        assert runner.wait(job_id, 60)
        assert api.get(f"/api/v1/jobs/{job_id}").json()["state"] == "converged"
        api.ctx.writer.flush(10)
        audit = api.get("/api/v1/audit", params={"target": "rig/0"}).json()["items"]
        [entry] = [a for a in audit if a["action"] == "robot.stop"]
        assert entry["detail"]["stopped_job_id"] is None
        assert entry["detail"]["ended_job_id"] == job_id
        assert entry["detail"]["ended_state"] == "converged"
        assert entry["detail"]["message"] == stop["message"]


def test_an_emergency_stop_while_a_job_starts_keeps_it_from_running(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The e-stop comes while a repositioning is being set up (its request accepted, its loop
    not started yet): the job does not run (409 in words, stored ``stopped``), and the robot
    does not move. Before: the stop answered "no job was running" and the job then started
    (it failed at its first move only because the fault latched)."""
    from server.services import repositioning

    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        entered, release = threading.Event(), threading.Event()
        build = repositioning.build_reference

        def slow_build(*args: Any, **kw: Any) -> Any:
            entered.set()
            release.wait(60)
            return build(*args, **kw)

        monkeypatch.setattr(repositioning, "build_reference", slow_build)
        answers: list[Any] = []
        starter = threading.Thread(
            target=lambda: answers.append(
                api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims")
            )
        )
        starter.start()
        try:
            assert entered.wait(60)
            q0 = api.get("/api/v1/devices").json()["robot"]["q"]
            stop = api.post("/api/v1/robot/stop", role="operator")
        finally:
            release.set()
        starter.join(60)
        assert stop.status_code == 200, stop.text
        problem = assert_problem(answers[0], 409)
        assert problem["type"].endswith("emergency-stopped"), problem
        assert "did not run" in problem["detail"] and "clear-fault" in problem["detail"]
        [job] = api.get("/api/v1/jobs").json()["items"]
        assert job["state"] == "stopped" and job["iteration"] == 0, job
        assert api.get("/api/v1/devices").json()["robot"]["q"] == q0
        assert api.ctx.runner.active is None and api.ctx.rig.holder is None


def test_an_emergency_stop_without_a_job_says_so(api: Api) -> None:
    r = api.post("/api/v1/robot/stop", role="operator")
    assert r.status_code == 200
    assert r.json()["stopped_job_id"] is None
    assert r.json()["message"].startswith("no job was running; the robot is halted")
    cleared = api.post("/api/v1/robot/clear-fault", role="operator").json()
    assert cleared["fault"] is None and "may move again" in cleared["message"]


# -- serve --help ------------------------------------------------------------------------


def test_serve_help_shows_the_defaults_the_docs_give() -> None:
    """``serve --help`` and the command-line synopsis (docs/deployment.md) agree."""
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    text = " ".join(out.split())
    deployment = (ROOT / "docs" / "deployment.md").read_text()
    synopsis = deployment.split("    octservo serve ", 1)[1].split("    octservo token", 1)[0]
    for flag, default in (
        ("host", "127.0.0.1"),
        ("port", "8000"),
        ("viser-port", "8080"),
        ("data-dir", "sessions"),
    ):
        assert re.search(rf"--{flag} [A-Z_]+ .*?\(default: {re.escape(default)}\b", text), flag
        assert re.search(rf"\[--{flag} \w \(default {re.escape(default)}\)", synopsis), flag


def test_a_stream_opened_as_the_job_ends_still_gets_its_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The job's state turns terminal in memory a moment before its terminal event is
    published (its end waits for the store first): a stream opened in that moment waits for
    the event. Before: it closed at once without any terminal event (seen under load in CI)."""
    from kits.api_testkit import follow_events

    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        runner = api.ctx.runner
        flushing, release = threading.Event(), threading.Event()
        flush = runner.writer.flush

        def held_flush(timeout_s: float) -> bool:
            flushing.set()
            release.wait(60)
            return flush(timeout_s)

        monkeypatch.setattr(runner.writer, "flush", held_flush)
        # The store takes the end only after the release too: the runner holds the job.
        from server.services import job_worker as worker_module

        end_write = worker_module.end_write

        def held_end_write(*args: Any, **kw: Any) -> Any:
            write = end_write(*args, **kw)

            def blocked(session: Any) -> None:
                release.wait(60)
                write(session)

            return blocked

        monkeypatch.setattr(worker_module, "end_write", held_end_write)
        body = {"method": "pca", "max_iterations": 1, "acquire_followup": False}
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        got: list[list[dict[str, Any]]] = []
        assert flushing.wait(60)
        assert runner.held(job_id) is not None and runner.held(job_id).view.state.terminal
        reader = threading.Thread(target=lambda: got.append(follow_events(api, job_id)))
        reader.start()
        deadline = time.monotonic() + 30
        while api.ctx.events.subscriber_count(job_id) == 0 and not got:  # the stream opens
            assert time.monotonic() < deadline, "the stream did not open"
            time.sleep(0.005)
        time.sleep(0.2)  # it has read the runner's buffer
        assert not got, f"the stream closed before the job's end: {got[0][-1]}"
        release.set()
        reader.join(30)
        assert got, "the stream never ended"
        assert got[0][-1]["event"] == "state", got[0][-1]
        assert got[0][-1]["data"]["state"] == "failed"  # one iteration: not converged
