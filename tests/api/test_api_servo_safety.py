"""Servo safety through the API (issue 8, items 2 and 3): the gains that oscillated or ran
into a limit cycle on the rig are refused with a sentence that says why and what to do; on a
rig whose settings would let them through, the job ends ``failed`` with the reason instead of
``converged``; a verdict is never given on errors whose signs cancel."""

from __future__ import annotations

from pathlib import Path

import pytest
from kits.api_testkit import (
    NEAR_POSE,
    assert_problem,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.bench.soak import BAD_KINDS
from server.servo.safety import SafetyEnvelope

OSCILLATING, LIMIT_CYCLE = BAD_KINDS["oscillating"], BAD_KINDS["limit-cycle"]  # issue 8's


@pytest.mark.parametrize("body", [OSCILLATING, LIMIT_CYCLE], ids=["λΔt=1.95", "λΔt=1.98"])
def test_gains_beyond_the_rigs_stability_margin_are_refused(tmp_path: Path, body: dict) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        problem = assert_problem(r, 422)
        assert problem["type"].endswith("unstable-gains")
        assert "calibration" in problem["detail"] and "1.8" in problem["detail"]
        assert api.get("/api/v1/jobs", role="viewer").json()["total"] == 0  # nothing started


@pytest.mark.parametrize(
    "bad",
    [{"lambda_t": 1e-320}, {"lambda_r": 0.0}, {"control_step_s": 1e-9}, {"tol_t_mm": 1e-9}],
)
def test_numbers_below_a_sane_minimum_are_refused(tmp_path: Path, bad: dict) -> None:
    with running_app(make_settings(tmp_path)) as api:
        r = api.post("/api/v1/biopsies/1/reposition", role="lims", json=bad)
        body = assert_problem(r, 422)
        assert body["errors"][0]["field"].startswith(f"body.{next(iter(bad))}")


def test_an_oscillating_loop_ends_failed_not_converged(tmp_path: Path) -> None:
    # A rig that claims a perfect calibration lets λΔt = 1.95 through; the real error (1°)
    # makes it a slowly decaying oscillation, which the loop must call by its name.
    lax = SafetyEnvelope(calibration_error_deg=0.0, max_contraction=0.99)
    with running_app(make_settings(tmp_path, safety=lax)) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        body = OSCILLATING | {"method": "pca+icp", "max_iterations": 200}
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        events = follow_events(api, job_id)
        final = api.get(f"/api/v1/jobs/{job_id}", role="viewer").json()
        assert final["state"] == "failed", final
        assert "oscillates" in final["reason"] and "smaller gains" in final["reason"]
        assert events[-1]["data"]["state"] == "failed"
        assert final["iteration"] < 40  # caught within a few windows, not at max_iterations
