"""Internal parameters behind their own routes (issue 12, point 7): a biopsy's answer carries
its scan's settings, not the 22 segmentation parameters (GET …/segmentation has them); a
job's ``params`` are the request's settings, not the fast strategy's ~25 tuning keys and
the estimate gate's bounds (GET /jobs/{id}/settings has every one)."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import NEAR_POSE, follow_events, make_settings, place, register_and_acquire
from kits.api_testkit import running_app as running

from server.api.schemas import RepositionRequest


def test_internal_settings_are_kept_apart_and_still_readable(tmp_path: Path) -> None:
    with running(make_settings(tmp_path / "d")) as api:
        ids = register_and_acquire(api)
        biopsy = api.get(f"/api/v1/biopsies/{ids['biopsy']}", role="viewer").json()
        assert "segmentation_params" not in biopsy["device_settings"]
        assert biopsy["device_settings"]["preset"] == "quarter"  # the scan's own stay
        seg = api.get(f"/api/v1/biopsies/{ids['biopsy']}/segmentation", role="viewer")
        assert seg.status_code == 200, seg.text
        sample_seg = api.get(f"/api/v1/samples/{ids['sample']}/segmentation", role="lims")
        assert seg.json() == sample_seg.json()  # what the reference was segmented with
        assert api.get("/api/v1/biopsies/999/segmentation", role="viewer").status_code == 404

        place(api, NEAR_POSE)
        r = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/reposition",
            role="operator",
            json={"strategy": "fast", "acquire_followup": True},
        )
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        assert set(r.json()["params"]) <= set(RepositionRequest.model_fields)
        final = follow_events(api, job_id)[-1]["data"]
        job = api.get(f"/api/v1/jobs/{job_id}", role="viewer").json()
        assert set(job["params"]) <= set(RepositionRequest.model_fields), job["params"]
        assert "fast" not in job["params"] and job["params"]["strategy"] == "fast"
        settings = api.get(f"/api/v1/jobs/{job_id}/settings", role="viewer")
        assert settings.status_code == 200, settings.text
        every = settings.json()["settings"]
        assert every["fast"]["n_verify"] >= 1 and "max_jump_deg" in every
        assert {k: every[k] for k in job["params"]} == job["params"]
        assert api.get("/api/v1/jobs/999/settings", role="viewer").status_code == 404
        assert final["state"] == "converged" and final.get("followup_biopsy_id"), final
        f = final["followup_biopsy_id"]  # a follow-up: its reference's set
        follow = api.get(f"/api/v1/biopsies/{f}/segmentation", role="viewer").json()
        assert follow == seg.json()
