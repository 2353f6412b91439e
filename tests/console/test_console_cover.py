"""A job whose sample a level coverslip's reflection blanked shows, on its page, what a person
should do: tilt the cover, in words (issue 21), not the words-only reason alone. A real job on
the simulator at ``rig`` realism: the ant under a coverslip facing the beam."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import NEAR_POSE, REFERENCE_POSE, prepare_reference
from kits.console_testkit import chromium, live_server, run_job

LEVEL_COVERSLIP = {"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 0.0}}


def test_the_job_page_shows_the_tilt_remedy(tmp_path: Path) -> None:
    with live_server(tmp_path, viser_port=None, realism="rig", preset="half") as server:
        with server.client("operator") as c:
            ant = {"translation_mm": REFERENCE_POSE[:3], "rotation_deg": REFERENCE_POSE[3:]}
            assert c.post("/api/v1/sim/placement", json=ant | {"sample": "ant"}).is_success
        ids = prepare_reference(server, external_id="PAT-COVER")
        with server.client("operator") as c:
            cover = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
            r = c.post("/api/v1/sim/placement", json=cover | {"artefacts": LEVEL_COVERSLIP})
            assert r.status_code == 200, r.text
        job = run_job(server, ids["biopsy"], NEAR_POSE)  # the artefacts in force stay
        assert job["state"] == "failed" and job["remedy"]["kind"] == "tilt_cover", job
        with chromium() as b:
            page = b.page
            page.goto(server.login_url("lims"))
            page.goto(f"{server.url}/#/jobs/{job['id']}")
            box = page.locator(".job-remedy .remedy[data-remedy=tilt-cover]")
            box.wait_for()
            words = box.inner_text()
            assert "Tilt the cover: tilt the coverslip by 2-3° against the beam" in words
            assert "clips the camera" in words and "the robot does the rest" in words
            assert "Put the sample back by hand" not in words
            assert b.errors_but_the_3d_view_off() == []
