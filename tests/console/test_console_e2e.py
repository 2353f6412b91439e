"""The console end to end in headless Chromium: log in with the login URL, register a patient
and a sample, acquire a reference, put the sample back, reposition and watch the plots fill
until ``converged``, compare the follow-up with its reference side by side, then stop a
second run by hand. The page asks no host but the app's own for anything.

``OCTSERVO_SCREENSHOTS=docs`` writes the screenshots (mid-run, converged, the biopsy
viewer) to ``docs/`` instead of the test's temporary directory."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from kits.console_testkit import Browser, LiveServer, chromium, live_server

#: Slow enough to stop by hand: the rotation closes 0.5 % of its error per iteration.
SLOW_RUN = {"control_step_s": "0.01", "max_iterations": "1000", "k_diverging": "100"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("console")) as s:
        yield s


@pytest.fixture
def browser(request: pytest.FixtureRequest) -> Iterator[Browser]:
    with chromium() as b:
        yield b
        # On a failure, what the page said helps more than a timeout.
        shown = b.page.evaluate(
            "() => [...document.querySelectorAll('.error, .toast, .state')].map(e => e.innerText)"
        )
        print("page said:", shown, "errors:", b.errors)


@pytest.fixture
def shots() -> Path | None:
    """Where the screenshots go: ``OCTSERVO_SCREENSHOTS`` (e.g. ``docs``), or nowhere (a
    full-page screenshot costs seconds of software rendering)."""
    out = os.environ.get("OCTSERVO_SCREENSHOTS")
    if not out:
        return None
    Path(out).mkdir(parents=True, exist_ok=True)
    return Path(out)


def screenshot(page: Any, shots: Path | None, name: str) -> None:
    if shots is not None:
        tidy_scene(page)
        page.screenshot(path=str(shots / name), full_page=True)


def job_attr(page: Any, name: str) -> str | None:
    return page.locator("section.job").first.get_attribute(f"data-{name}")


def wait_iterations(page: Any, n: int, timeout_ms: int = 60_000) -> None:
    page.wait_for_function(
        "n => Number(document.querySelector('section.job')?.dataset.iterations || 0) >= n",
        arg=n,
        timeout=timeout_ms,
    )


def confirm(page: Any, name: str) -> None:
    """Answer the console's confirmation of a move with its action's button."""
    page.locator("dialog.confirm[open]").get_by_role("button", name=name).click()


def place_sample_back(page: Any) -> None:
    """The simulator's placement at the pose the form proposes (near the reference)."""
    page.get_by_label("Where").select_option("given")
    page.locator("form.action").get_by_role("button", name="Put the sample back").click()
    with page.expect_response(lambda r: r.url.endswith("/api/v1/sim/placement")) as placed:
        confirm(page, "Put the sample back")
    assert placed.value.status == 200, placed.value.text()


def reposition(page: Any) -> None:
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    confirm(page, "Reposition")


def tidy_scene(page: Any) -> None:
    """For the screenshots: close viser's note about software WebGL (no GPU here) and give
    it a moment to draw. Best effort: the test never depends on it."""
    close = page.frame_locator("iframe.scene").locator("button.mantine-Notification-closeButton")
    try:
        close.evaluate_all("buttons => buttons.forEach(b => b.click())")
    except Exception as exc:  # the note may not be there (a GPU), or viser may change
        print("could not close viser's notes:", exc)
    page.wait_for_timeout(600)


def chart_points(page: Any) -> dict[str, int]:
    """Samples drawn per chart of the job panel (``data-points`` of each canvas)."""
    return page.evaluate(
        """() => Object.fromEntries([...document.querySelectorAll('section.job canvas.chart')]
            .map((c, i) => [c.dataset.dof || c.getAttribute('aria-label') + i,
                            Number(c.dataset.points)]))"""
    )


def test_operator_repositions_and_stops_in_the_browser(
    server: LiveServer, browser: Browser, shots: Path | None
) -> None:
    page = browser.page
    page.on("websocket", lambda ws: browser.requests.append(ws.url))

    # The login URL: the server takes the token into an HttpOnly cookie and drops it from
    # the address bar.
    page.goto(server.login_url("operator"))
    page.get_by_role("heading", name="Patients, samples, biopsies").wait_for()
    assert "token" not in page.url
    assert server.tokens["operator"] not in page.content()
    page.get_by_text("operator-test (operator)").wait_for()

    page.get_by_label("LIMS patient id").fill("PAT-E2E-1")
    page.get_by_role("button", name="Register the patient").click()
    page.get_by_role("button", name="PAT-E2E-1").wait_for()
    page.get_by_label("Sample label").fill("left wing")
    page.get_by_label("Tissue type").fill("insect")
    page.get_by_role("button", name="Register the sample").click()
    page.get_by_role("button", name="left wing (insect)").wait_for()

    page.get_by_role("button", name="Acquire reference").click()
    page.get_by_text("Reference 1", exact=False).first.wait_for()
    assert page.get_by_role("radio").is_checked()

    # Put the sample back near the reference (the form starts from the reference's pose).
    place_sample_back(page)

    # Reposition with the API's defaults; the follow-up is shown in the 3D view at the end.
    page.wait_for_selector("section.actions[data-ready='1']")
    assert page.locator("input[name=lambda_t]").input_value() == "3"
    with page.expect_response(
        lambda r: r.url.endswith("/api/v1/scene/followup") and r.request.method == "POST",
        timeout=60_000,
    ) as shown:
        reposition(page)
        page.wait_for_selector("section.job[data-state=converged]", timeout=60_000)
    assert shown.value.status == 204
    state = page.locator("section.job .state")
    # The console sends the API's defaults (an empty body): its verdict in plain words above,
    # the criterion the API's default strategy judged by behind Advanced.
    assert state.inner_text().startswith("Converged")
    assert page.locator(".step-3 .big-status").inner_text().startswith("Back at its reference")
    page.locator("section.job summary").click()
    assert "Criterion: converged means" in page.locator("section.job .criterion").inner_text()
    n = int(job_attr(page, "iterations") or 0)
    assert n >= 3
    points = chart_points(page)
    assert all(v == n for k, v in points.items() if k != "centroid7"), points
    assert len(points) == 9  # six errors (Fig. 8), v and ω (Fig. 9), the centroid's path
    final = page.locator("tr[data-row='final error'] td")
    values = [float(v) for v in final.all_inner_texts()[:3]]
    assert max(abs(v) for v in values) < 10  # µm: within tolerance
    screenshot(page, shots, "console_converged.png")

    # The follow-up beside its reference: one slider moves both.
    page.locator(".step-3").get_by_role(
        "link", name="Compare the follow-up with its reference"
    ).click()
    ref = page.locator("img.slice-img[data-role=reference]")
    fu = page.locator("img.slice-img[data-role=follow-up]")
    for img in (ref, fu):
        img.and_(page.locator("[data-loaded]")).wait_for()
    assert ref.get_attribute("data-axis") == "surface"  # the surface seen from above first
    page.get_by_label("View").select_option("y")
    for img in (ref, fu):
        img.and_(page.locator("[data-axis=y][data-loaded]")).wait_for()
    assert ref.get_attribute("data-index") == fu.get_attribute("data-index")
    page.locator("input[name=position]").fill("20")
    for img in (ref, fu):
        page.wait_for_function(
            "el => el.dataset.index === '20' && el.dataset.loaded === el.dataset.src",
            arg=img.element_handle(),
        )
    sizes = [
        img.evaluate("el => [el.naturalWidth, el.naturalHeight, el.complete]") for img in (ref, fu)
    ]
    assert sizes[0] == sizes[1] and sizes[0][0] > sizes[0][1] > 0
    page.get_by_text("Unchanged: that distance within 20 µm").wait_for()
    screenshot(page, shots, "console_viewer.png")

    # A second run, slow on purpose: stop it by hand once the plots are filling.
    page.get_by_role("link", name="Console").click()
    page.wait_for_selector("section.actions[data-ready='1']")
    page.get_by_text("› reference biopsy 1.").wait_for()  # the form starts from its pose
    place_sample_back(page)
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    page.get_by_label("Strategy").select_option("paper")  # the gains serve only there
    for name, value in SLOW_RUN.items():
        page.locator(f"input[name={name}]").fill(value)
    first_job = page.locator("section.job").get_attribute("data-job-id")
    reposition(page)
    page.wait_for_function(
        "first => { const j = document.querySelector('section.job');"
        " return j && j.dataset.jobId !== first && j.dataset.state === 'running'; }",
        arg=first_job,
    )
    wait_iterations(page, 12)
    screenshot(page, shots, "console_running.png")
    stop = page.get_by_role("button", name="Stop this job")
    assert stop.is_enabled()
    stop.click()
    page.wait_for_selector("section.job[data-state=stopped]", timeout=30_000)
    assert "stopped by operator-test" in state.inner_text()
    assert stop.is_disabled()
    job_id = int(page.locator("section.job").get_attribute("data-job-id") or 0)
    with server.client("viewer") as c:
        job = c.get(f"/api/v1/jobs/{job_id}").json()
    assert job["state"] == "stopped"
    assert job["iteration"] < 1000
    assert job["followup_biopsy_id"] is None

    assert browser.foreign_requests(server.url) == []
    assert any(u.endswith("/viewer") and u.startswith("ws://") for u in browser.requests)
    assert browser.errors == []
