"""The ``settled`` end and every job's 95 % bound through the API (issue 23, point 2): the
schema lists the state and the bound's fields with their units; a job asked for a tolerance
below what its estimate can measure ends ``settled``, says within what in its reason, its
fields and its terminal event, and acquires its follow-up biopsy marked as settled."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import (
    REFERENCE_POSE,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.api.app import create_app


def test_the_schema_lists_settled_and_the_bound_with_its_units(tmp_path: Path) -> None:
    spec = create_app(make_settings(tmp_path)).openapi()
    schemas = spec["components"]["schemas"]
    assert "settled" in schemas["JobState"]["enum"]
    job = schemas["Job"]["properties"]
    assert {"final_error_estimate", "bound95", "bound_scans"} <= set(job)
    closeness = schemas["Closeness"]["properties"]
    assert set(closeness) == {"t_um", "r_deg"}
    assert "µm" in closeness["t_um"]["description"] and "deg" in closeness["r_deg"]["description"]


def test_a_tolerance_below_the_estimates_floor_ends_settled_with_its_bound(
    tmp_path: Path,
) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        place(api, (REFERENCE_POSE[0] + 0.3, *REFERENCE_POSE[1:5], REFERENCE_POSE[5] + 2.0))
        body = {"strategy": "fast", "tol_t_mm": 0.001, "tol_r_deg": 0.01}
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202, r.text
        events = follow_events(api, r.json()["id"])
        job = api.get(f"/api/v1/jobs/{r.json()['id']}").json()
        metrics = api.get("/metrics", role="viewer").text
    assert job["state"] == "settled", job["reason"]
    bound, estimate = job["bound95"], job["final_error_estimate"]
    assert bound["t_um"] > 1.0  # above the tolerance asked for (pca+icp's unseen 3 µm)
    assert bound["t_um"] <= 10.0 and bound["r_deg"] <= 0.1  # within 10x it: usable
    assert estimate["t_um"] <= bound["t_um"] and job["bound_scans"] >= 4
    assert f"back within ±{bound['r_deg']:.2f}° and ±{bound['t_um']:.0f} µm" in job["reason"]
    end = [e for e in events if e["event"] == "state"][-1]["data"]
    assert end["state"] == "settled" and end["bound"]["bound95"] == bound
    # Its own state in the metrics, beside the other ends (each counted from zero).
    assert 'octservo_jobs{rig="sim",state="settled"} 1.0' in metrics
    assert 'octservo_jobs_ended_total{rig="sim",state="settled"} 1.0' in metrics
    assert 'octservo_jobs_ended_total{rig="sim",state="converged"} 0.0' in metrics
    assert job["followup_biopsy_id"] is not None  # settled acquires it too, marked so
    with running_app(make_settings(tmp_path)) as api:
        followup = api.get(f"/api/v1/biopsies/{job['followup_biopsy_id']}").json()
    assert followup["device_settings"]["servo_state"] == "settled"
    assert followup["device_settings"]["servo_bound"]["bound95"] == bound
