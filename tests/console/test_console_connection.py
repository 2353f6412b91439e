"""When things go wrong between the browser and the server (issue 12, point 3), in headless
Chromium: a failed job's "Try again" button (confirmed, then the same settings again); and
a server that stops answering while a job runs — the NO CONNECTION banner at the top, the
job view saying its live stream dropped, "Reconnect" once it gave up, and the plots going on
from where they stopped once the server answers again.

The 3D view is off here (viser's software WebGL costs the loaded test machine seconds)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import Browser, LiveServer, chromium, live_server, run_job, start_slow_job

#: The fields a "Try again" repeats (jobview.js's REQUEST_FIELDS).
REQUEST_FIELDS = (
    "method",
    "lambda_t",
    "lambda_r",
    "control_step_s",
    "tol_t_mm",
    "tol_r_deg",
    "k_converged",
    "convergence",
    "k_diverging",
    "max_iterations",
    "min_points",
    "strategy",
)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("connection"), viser_port=None) as s:
        yield s


@pytest.fixture
def browser(server: LiveServer) -> Iterator[Browser]:
    with chromium(width=1366, height=768) as b:
        yield b


def _iterations(page: Any) -> int:
    return int(page.locator("section.job").get_attribute("data-iterations") or 0)


def test_a_failed_job_offers_try_again_confirmed_with_the_same_settings(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-RETRY")
    job = run_job(server, ids["biopsy"], NEAR_POSE, max_iterations=2, method="pca")
    assert job["state"] == "failed" and "not converged after 2 iterations" in job["reason"]
    page = browser.page
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.goto(server.login_url("lims"))
    page.goto(f"{server.url}/#/jobs/{job['id']}")
    remedy = page.locator(".job-remedy .remedy[data-remedy=servo]")
    remedy.wait_for()
    assert "What to do: Start again" in remedy.inner_text()
    button = remedy.get_by_role("button", name="Try again with the same settings")

    # It moves the robot: confirmed first, and a Cancel sends nothing.
    before = len(posts)
    button.click()
    dialog = page.locator("dialog.confirm[open]")
    assert f"Reposition to reference {ids['biopsy']} again?" in dialog.inner_text()
    assert (
        "Most iterations" in dialog.inner_text() and "2" in dialog.locator("dd").all_inner_texts()
    )
    dialog.get_by_role("button", name="Cancel").click()
    page.wait_for_timeout(300)
    assert [u for u in posts[before:] if "/reposition" in u] == []

    button.click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Reposition again").click()
    page.wait_for_function(f"() => /#\\/jobs\\/(?!{job['id']}$)\\d+$/.test(location.hash)")
    again_id = int(page.evaluate("() => location.hash.split('/').pop()"))
    page.locator(f"section.job[data-job-id='{again_id}']").wait_for()
    with server.client("viewer") as c:
        again = c.get(f"/api/v1/jobs/{again_id}").json()
    assert again["biopsy_id"] == job["biopsy_id"] and again["created_by"].startswith("lims-test")
    for f in REQUEST_FIELDS:
        assert again["params"].get(f) == job["params"].get(f), f


def _first_events(server: LiveServer, job_id: int, n_iterations: int) -> str:
    """The job's event stream as the server sent it, up to its ``n_iterations``-th
    iteration event: what a connection delivered before it dropped."""
    blocks: list[str] = []
    seen = 0
    with (
        server.client("viewer") as c,
        c.stream("GET", f"/api/v1/jobs/{job_id}/events") as r,
    ):
        block: list[str] = []
        for line in r.iter_lines():
            if line:
                block.append(line)
                continue
            if block:
                blocks.append("\n".join(block))
                seen += any(b == "event: iteration" for b in block)
                block = []
            if seen >= n_iterations:
                break
    return "".join(b + "\n\n" for b in blocks)


def test_a_server_that_stops_answering_shows_the_banner_and_the_stream_resumes(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-NOCONN")
    job = start_slow_job(server, ids["biopsy"])
    try:
        head = _first_events(server, job["id"], 3)
        down = threading.Event()
        streams = {"n": 0}

        def network(route: Any) -> None:
            if down.is_set():
                route.abort("connectionrefused")  # the server does not answer
            elif route.request.url.endswith(f"/jobs/{job['id']}/events") and streams["n"] == 0:
                streams["n"] += 1
                down.set()  # its first stream delivers 3 iterations, then the line goes
                route.fulfill(status=200, headers={"Content-Type": "text/event-stream"}, body=head)
            else:
                route.continue_()

        page = browser.page
        page.route("**/api/v1/**", network)
        # Straight to the job's page (no monitoring page first, whose job view would stream).
        page.goto(server.login_url("viewer") + f"#/jobs/{job['id']}")

        # The stream dropped: said in the job view, and the banner tops the page.
        dropped = page.locator(".stream-state[data-stream=dropped]")
        dropped.wait_for()
        assert (
            "Live updates lost" in dropped.inner_text() and "reconnecting" in dropped.inner_text()
        )
        assert _iterations(page) == 3
        banner = page.locator("[data-banner=fault]")
        banner.wait_for()
        assert "NO CONNECTION" in banner.inner_text()
        assert "Check that octservo is running" in banner.inner_text()
        box = banner.bounding_box()
        assert box is not None and box["y"] >= 0 and box["y"] + box["height"] <= 768

        # Given up after its retries: what happened, what to do, and Reconnect.
        lost = page.locator(".stream-state[data-stream=lost] .remedy[data-remedy=connection]")
        lost.wait_for(timeout=30_000)
        text = lost.inner_text()
        assert "Not connected: live updates stopped: the server does not answer" in text
        assert "What to do: Check that octservo is running" in text

        # The server answers again: the banner goes, Reconnect resumes the live plots.
        down.clear()
        page.wait_for_selector(".banner[data-state=clear]", state="attached")
        lost.get_by_role("button", name="Reconnect").click()
        page.wait_for_function(
            "() => Number(document.querySelector('section.job')?.dataset.iterations || 0) > 3"
        )
        page.locator(".stream-state .remedy").wait_for(state="detached")
    finally:
        with server.client("lims") as c:
            c.post(f"/api/v1/jobs/{job['id']}/stop")
