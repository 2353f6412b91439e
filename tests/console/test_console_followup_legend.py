"""The 3D view's follow-up legend is there whenever the follow-up is drawn (new-user audit,
point 2): the scene outlives a page, so a console opened or reloaded after a converged job
lists the distance-coloured follow-up with its colour scale in µm (the comparison's
``colour_scale_mm``), on the console and on the monitoring page.

viser runs (the follow-up cloud needs a scene) but the page's iframe gets a stub: the legend
is the console's, and viser's software WebGL would cost the loaded test machine seconds."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import LiveServer, chromium, converged_job, live_server

STUB = "<!doctype html><div id=root></div>"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("legend"), viser_port=0) as s:
        yield s


def test_the_followup_legend_survives_a_reload(server: LiveServer) -> None:
    ids = prepare_reference(server, external_id="PAT-LEGEND")
    job = converged_job(server, ids["biopsy"], NEAR_POSE, tol_t_mm=0.005, tol_r_deg=0.05)
    fu = job["followup_biopsy_id"]
    # What the console does once a job it watched converged: the follow-up in the 3D view.
    with server.client("lims") as c:
        assert c.post("/api/v1/scene/followup", json={"biopsy_id": fu}).status_code == 204
        top_um = 1000 * c.get(f"/api/v1/biopsies/{fu}/comparison").json()["colour_scale_mm"]
    with chromium(width=1366, height=768) as b:
        page = b.page
        page.route("**/viewer/**", lambda r: r.fulfill(content_type="text/html", body=STUB))
        for url in (server.login_url("operator"), f"{server.url}/#/monitor"):
            page.goto(url)
            page.reload()  # the page that drew nothing itself
            entry = page.locator(".scene-panel li[data-legend=followup]")
            entry.wait_for(state="visible")
            assert float(entry.get_attribute("data-scale-um") or 0) == pytest.approx(top_um)
            text = entry.inner_text()
            assert f"follow-up {fu}" in text and f"reference {ids['biopsy']}" in text
            assert "purple 0 µm" in text and f"yellow {top_um:.1f} µm or more" in text
    # Hidden again (a new job): the entry goes with the cloud.
    with server.client("lims") as c:
        assert c.post("/api/v1/scene/followup", json={"biopsy_id": None}).status_code == 204
    with chromium(width=1366, height=768) as b:
        b.page.route("**/viewer/**", lambda r: r.fulfill(content_type="text/html", body=STUB))
        b.page.goto(server.login_url("operator"))
        b.page.locator(".scene-panel li[data-legend=reference]").wait_for()
        b.page.wait_for_timeout(500)
        assert b.page.locator(".scene-panel li[data-legend=followup]").is_hidden()
