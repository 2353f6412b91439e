"""A job started with the robot near a travel limit says so (issue 26): ``Job.warnings``, in
the start's answer and in the job's reads; none from home."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import NEAR_POSE, follow_events, make_settings, place, register_and_acquire
from kits.api_testkit import running_app as running


def test_a_job_started_near_a_limit_warns_one_from_home_does_not(tmp_path: Path) -> None:
    with running(make_settings(tmp_path / "d")) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        url = f"/api/v1/biopsies/{ids['biopsy']}/reposition"
        home = api.post(url, role="lims", json={"acquire_followup": False})
        assert home.status_code == 202, home.text
        assert home.json()["warnings"] == []
        follow_events(api, home.json()["id"])

        api.post("/api/v1/robot/home", role="operator")
        api.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 29.6])  # 0.4° from 30°
        place(api, NEAR_POSE)
        r = api.post(url, role="lims", json={"acquire_followup": False})
        assert r.status_code == 202, r.text
        warnings = r.json()["warnings"]
        assert len(warnings) == 1, warnings  # W only: every other axis has room
        assert warnings[0].startswith("the hexapod is 0.40° from its W travel limit (+30°")
        assert "home the robot first" in warnings[0]
        follow_events(api, r.json()["id"])
        job = api.get(f"/api/v1/jobs/{r.json()['id']}", role="viewer").json()
        assert job["warnings"] == warnings  # stored with the job
        listed = api.get("/api/v1/jobs", role="viewer").json()["items"]
        assert [j["warnings"] for j in listed] == [warnings, []]
        # Words for its start, not a setting of its loop.
        settings = api.get(f"/api/v1/jobs/{job['id']}/settings", role="viewer").json()
        assert "start_warnings" not in settings["settings"]
        assert "start_warnings" not in job["params"]
