"""Restarts: a new app over the same data dir keeps every biopsy and trace and marks a job an
earlier process left running as ``interrupted``; a shutdown stops a running job cleanly."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from kits.api_testkit import (
    NEAR_POSE,
    assert_problem,
    follow_events,
    issue_tokens,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.store import open_database
from server.store import repository as repo
from server.store.models import JobState


def _fake_record(i: int) -> dict:
    return {
        "iteration": i,
        "time_s": 0.5 * i,
        "T_oct_sample": np.eye(4),
        "error": [0.1 / (i + 1), 0, 0, 0, 0, 1.0],
        "v_c": np.zeros(6),
        "robot_q": np.zeros(6),
        "n_points": 500,
        "timings_s": {"acquire": 0.01},
    }


def test_restart_keeps_everything_and_interrupts_the_unfinished_job(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    tokens = issue_tokens(settings)
    with running_app(settings, tokens) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        job1 = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims").json()
        assert follow_events(api, job1["id"])[-1]["data"]["state"] == "converged"
        before = {
            "job": api.get(f"/api/v1/jobs/{job1['id']}").json(),
            "trace": api.get(f"/api/v1/jobs/{job1['id']}/trace").json(),
        }
        fu_id = before["job"]["followup_biopsy_id"]
        biopsies = {b: api.get(f"/api/v1/biopsies/{b}").json() for b in (ids["biopsy"], fu_id)}

    # A process that died mid-run: a job left running with two iterations stored.
    with open_database(tmp_path) as db, db.session() as s:
        ref = repo.get_biopsy(s, ids["biopsy"])
        job2 = repo.create_job(s, reference_biopsy=ref, params={"method": "pca"}, created_by="x")
        repo.update_job_state(s, job2, state=JobState.RUNNING)
        repo.append_trace(s, job2, [_fake_record(0), _fake_record(1)])
        job2_id = job2.id

    with running_app(settings, tokens) as api:
        j2 = api.get(f"/api/v1/jobs/{job2_id}", role="viewer").json()
        assert j2["state"] == "interrupted"
        assert "server stopped" in j2["reason"]
        assert j2["iteration"] == 2
        assert len(api.get(f"/api/v1/jobs/{job2_id}/trace").json()["rows"]) == 2
        events = follow_events(api, job2_id)
        assert [(e["event"], e["data"].get("state")) for e in events] == [
            ("state", "queued"),
            ("state", "running"),
            ("iteration", None),
            ("iteration", None),
            ("state", "interrupted"),
        ]
        # The finished job, its trace and both biopsies are as they were.
        assert api.get(f"/api/v1/jobs/{job1['id']}").json() == before["job"]
        assert api.get(f"/api/v1/jobs/{job1['id']}/trace").json() == before["trace"]
        for b, meta in biopsies.items():
            assert api.get(f"/api/v1/biopsies/{b}").json() == meta
            assert api.get(f"/api/v1/biopsies/{b}/volume").status_code == 200  # SHA checked
        assert api.get(f"/api/v1/biopsies/{fu_id}/comparison").status_code == 200
        audit = api.get(f"/api/v1/audit?target=job/{job2_id}", role="admin").json()["items"]
        assert audit[0]["action"] == "job.interrupt"
        assert 'octservo_jobs{rig="sim",state="interrupted"} 1.0' in api.get("/metrics").text
        # An interrupted job cannot be stopped; the rig is free for a new one.
        assert_problem(api.post(f"/api/v1/jobs/{job2_id}/stop", role="lims"), 409)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims")
        assert r.status_code == 202
        assert follow_events(api, r.json()["id"])[-1]["data"]["state"] == "converged"


def test_shutdown_stops_a_running_job_cleanly(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    tokens = issue_tokens(settings)
    with running_app(settings, tokens) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        body = {
            "strategy": "paper",
            "control_step_s": 0.01,
            "max_iterations": 1000,
            "k_diverging": 100,
        }  # slow, steady
        job = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        job_id = job.json()["id"]
        started = threading.Event()
        api.ctx.runner.active.loop.subscribe(lambda _r: started.set())
        assert started.wait(30)
    # The context has exited: the lifespan stopped the job before closing the store.
    with running_app(settings, tokens) as api:
        j = api.get(f"/api/v1/jobs/{job_id}").json()
        assert j["state"] == "stopped"
        assert j["reason"] == "the server shut down"
        assert j["iteration"] >= 1
        assert len(api.get(f"/api/v1/jobs/{job_id}/trace").json()["rows"]) == j["iteration"]
