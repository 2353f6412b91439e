"""Marked sites in the console (issue 23, point 4): on the biopsy viewer a click on the
reference's en-face view marks a site where it was clicked (its label and radius asked
for), the site is listed and drawn, and Delete removes it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from kits.api_testkit import REFERENCE_POSE, prepare_reference
from kits.console_testkit import LiveServer, chromium, live_server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(Path(tmp_path_factory.mktemp("sites"))) as s:
        yield s


def _answering(page: Any) -> list[str]:
    """The replies to the page's prompts and confirms, in order (one handler: append to the
    list it returns); a dialog with no reply left is dismissed."""
    queue: list[str] = []
    page.on("dialog", lambda d: d.accept(queue.pop(0)) if queue else d.dismiss())
    return queue


def test_a_click_on_the_en_face_view_marks_a_site(server: LiveServer) -> None:
    ids = prepare_reference(server, external_id="PAT-SITES")
    with server.client("viewer") as c:
        fov = c.get(f"/api/v1/biopsies/{ids['biopsy']}/grid").json()["fov_mm"]
    x_mm, y_mm = REFERENCE_POSE[:2]  # the sample's centre at the reference
    with chromium(width=1366, height=900) as b:
        page = b.page
        page.goto(server.login_url("operator"))
        page.goto(f"{server.url}/#/biopsies/{ids['biopsy']}")
        img = page.locator("img.slice-img[data-role=reference]")
        img.wait_for()
        page.wait_for_function(
            "() => document.querySelector('img.slice-img[data-role=reference]')?.dataset.loaded"
        )
        box = img.bounding_box()
        assert box is not None
        replies = _answering(page)
        replies += ["vein crossing", "0.4"]
        img.click(position={"x": x_mm / fov[0] * box["width"], "y": y_mm / fov[1] * box["height"]})
        entry = page.locator(".site-list li[data-site]")
        entry.wait_for()
        assert "vein crossing" in entry.inner_text() and "radius 0.400 mm" in entry.inner_text()
        assert page.locator(".site-overlay circle").count() == 1
        with server.client("viewer") as c:
            (site,) = c.get(f"/api/v1/biopsies/{ids['biopsy']}/sites").json()
        assert site["label"] == "vein crossing" and site["radius_mm"] == 0.4
        # Where it was clicked, to a pixel of the image (the view spans the field).
        pixel_mm = fov[0] / box["width"]
        assert abs(site["center_mm"][0] - x_mm) <= 2 * pixel_mm
        assert abs(site["center_mm"][1] - y_mm) <= 2 * pixel_mm

        # Delete (confirmed): gone from the list, the drawing and the store.
        replies.append("")  # the confirm
        page.get_by_role("button", name="Delete site vein crossing").click()
        page.locator(".site-list li.muted", has_text="none yet").wait_for()
        assert page.locator(".site-overlay circle").count() == 0
        assert b.errors_but_the_3d_view_off() == []
    with server.client("viewer") as c:
        assert c.get(f"/api/v1/biopsies/{ids['biopsy']}/sites").json() == []
