"""A job that ended with the sample beyond the robot's reach shows, on its page, what a person
should do: the turn and the shift in words and as a picture on the en-face view's axes
(issue 24, point 2), not "home the robot". A real job on the simulator, turned 36° about z."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from kits.api_testkit import REFERENCE_POSE, prepare_reference
from kits.console_testkit import chromium, live_server, run_job

#: Where the picture goes (``OCTSERVO_SCREENSHOTS``, e.g. ``docs``), or nowhere: a test run
#: must not rewrite a tracked file.
SHOTS = os.environ.get("OCTSERVO_SCREENSHOTS")


@pytest.mark.parametrize("size", [(1366, 768), (1920, 1080)])
def test_the_job_page_shows_the_hand_remedy_and_its_picture(
    tmp_path: Path, size: tuple[int, int]
) -> None:
    with live_server(tmp_path, viser_port=None) as server:
        ids = prepare_reference(server, external_id="PAT-REACH")
        turned = (*REFERENCE_POSE[:5], REFERENCE_POSE[5] + 36.0)
        job = run_job(server, ids["biopsy"], turned)
        assert job["state"] == "failed" and job["remedy"]["kind"] == "replace_sample", job
        with chromium(width=size[0], height=size[1]) as b:
            page = b.page
            page.goto(server.login_url("lims"))
            page.goto(f"{server.url}/#/jobs/{job['id']}")
            box = page.locator(".job-remedy .remedy.replace")
            box.wait_for()
            words = box.inner_text()
            assert "Put the sample back by hand: turn the sample about 3" in words
            assert "counter-clockwise" in words or "clockwise" in words
            assert "safety envelope" in words and "Home the robot" not in words
            picture = box.locator("svg.replace-picture")
            assert picture.get_attribute("aria-label") == job["remedy"]["words"]
            assert picture.locator("path.now").count() == 1
            assert picture.locator("path.goal").count() == 1
            bounds = picture.bounding_box()
            assert bounds is not None and bounds["width"] > 150 and bounds["height"] > 100
            assert b.errors_but_the_3d_view_off() == []
            if size == (1366, 768) and SHOTS:
                box.screenshot(path=str(Path(SHOTS) / "console_replace.png"))
