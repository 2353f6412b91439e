"""The console in headless Chromium for who may do what: without a token it shows only its
login (the API and the viewer refuse it); a viewer gets the read-only monitoring page that
follows a live job; an operator's emergency stop halts a run and leaves the hexapod faulted
until the fault is cleared."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from kits.api_testkit import prepare_reference
from kits.console_testkit import (
    Browser,
    LiveServer,
    choose_reference,
    chromium,
    live_server,
    start_slow_job,
)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    # The 3D view off: viser's software WebGL starves the page's clicks on a loaded machine,
    # and nothing here looks at it (test_console_e2e does).
    with live_server(tmp_path_factory.mktemp("roles"), viser_port=None) as s:
        yield s


@pytest.fixture
def browser() -> Iterator[Browser]:
    with chromium(width=1400, height=1000) as b:
        yield b


def test_without_a_token_the_console_shows_only_its_login(
    server: LiveServer, browser: Browser
) -> None:
    page = browser.page
    answers: dict[str, int] = {}
    page.on("response", lambda r: answers.setdefault(r.url.removeprefix(server.url), r.status))
    page.goto(server.url + "/")
    page.get_by_role("heading", name="Sign in").wait_for()
    assert answers["/api/v1/session"] == 401
    assert not page.locator("section.panel.devices").count()
    assert not page.locator("iframe").count()
    assert page.locator("#estop").is_disabled()  # visible, but nothing to stop without a token
    # The page's own requests for data and the viewer, without the cookie: refused.
    for path in ("/api/v1/devices", "/api/v1/patients", "/viewer/"):
        assert page.request.get(server.url + path).status == 401
    page.get_by_label("token").fill("not-a-token")
    page.get_by_role("button", name="Sign in").click()
    page.get_by_text("This token is unknown or revoked").wait_for()

    # A viewer's token: the monitoring page only, nothing to act with.
    page.get_by_label("token").fill(server.tokens["viewer"])
    page.get_by_role("button", name="Sign in").click()
    page.get_by_role("heading", name="Recent jobs").wait_for()
    assert page.get_by_text("viewer-test (viewer)").is_visible()
    assert page.get_by_role("link", name="Console").count() == 0
    assert page.get_by_role("button", name="Acquire reference").count() == 0
    assert page.locator("#estop").is_disabled()
    assert page.locator("#estop").get_attribute("title") == "needs the operator role"
    page.goto(server.url + "/#/")  # asking for the console still lands on the monitor
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.get_by_role("button", name="Sign out").click()
    page.get_by_role("heading", name="Sign in").wait_for()
    assert page.request.get(server.url + "/api/v1/devices").status == 401
    assert browser.foreign_requests(server.url) == []


@pytest.mark.slow
def test_viewer_watches_a_live_job_on_the_monitoring_page(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-MONITOR")
    page = browser.page
    page.goto(server.login_url("viewer"))
    page.get_by_role("heading", name="Recent jobs").wait_for()
    job = start_slow_job(server, ids["biopsy"])
    page.get_by_text(f"The rig is repositioning now: job {job['id']}.").wait_for(timeout=30_000)
    page.wait_for_function(
        "() => Number(document.querySelector('section.job')?.dataset.iterations || 0) >= 8"
    )
    assert page.get_by_role("button", name="Stop this job").count() == 0  # read-only
    assert page.locator(f"table.jobs a[href='#/jobs/{job['id']}']").count() == 1
    with server.client("lims") as c:
        assert c.post(f"/api/v1/jobs/{job['id']}/stop").json()["state"] == "stopped"
    page.wait_for_selector("section.job[data-state=stopped]")
    page.get_by_text(f"The rig is not repositioning now. The latest job, {job['id']}:").wait_for()
    assert browser.foreign_requests(server.url) == []
    assert browser.errors_but_the_3d_view_off() == []


@pytest.mark.slow
def test_emergency_stop_halts_a_run_until_the_fault_is_cleared(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-ESTOP")
    page = browser.page
    page.goto(server.login_url("operator"))
    page.get_by_role("heading", name="Patients, samples, biopsies").wait_for()
    choose_reference(page, patient="PAT-ESTOP", biopsy_id=ids["biopsy"])
    job = start_slow_job(server, ids["biopsy"])
    page.reload()  # the console finds the running job itself (and the user's choice stays)
    page.wait_for_selector(f"section.job[data-job-id='{job['id']}'][data-state=running]")
    page.locator("#estop").click()
    page.wait_for_selector("section.job[data-state=stopped]")
    assert "emergency stop" in page.locator("section.job .state").inner_text()
    page.get_by_text("The hexapod stays faulted").wait_for()
    clear = page.locator(".banner .banner-clear")  # the banner at the top says it and clears it
    clear.wait_for()
    reposition = page.get_by_role("button", name="Reposition", exact=True)
    assert reposition.is_disabled()
    clear.click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Clear the fault").click()
    page.get_by_text("The hexapod fault is cleared").wait_for()
    page.wait_for_function("() => !document.querySelector('.devices .bad')")
    assert reposition.is_enabled()
    assert browser.foreign_requests(server.url) == []
    assert browser.errors_but_the_3d_view_off() == []


def test_an_api_refusal_is_shown_in_words(server: LiveServer, browser: Browser) -> None:
    """A repositioning the API refuses (λΔt ≥ 2 makes the discrete loop unstable): the
    problem's detail reaches the operator as a sentence, and nothing starts."""
    ids = prepare_reference(server, external_id="PAT-REFUSED")
    page = browser.page
    page.goto(server.login_url("lims"))
    page.wait_for_selector("section.actions[data-ready='1']")
    choose_reference(page, patient="PAT-REFUSED", biopsy_id=ids["biopsy"])
    assert page.get_by_role("button", name="Acquire reference").is_disabled()  # operator's
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    page.locator("input[name=control_step_s]").fill("1")  # λt Δt = 3
    page.get_by_role("button", name="Reposition", exact=True).click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Reposition").click()
    error = page.locator("section.actions .action-message .remedy")
    error.wait_for()
    text = error.inner_text()
    assert text.startswith("Failed: Could not start the repositioning:")
    assert "Δt" in text or "dt" in text.lower()
    assert "{" not in text  # words, not JSON
    with server.client("viewer") as c:
        assert c.get("/api/v1/jobs?state=running").json()["total"] == 0


def test_an_axis_at_its_limit_is_shown_and_homing_clears_it(
    server: LiveServer, browser: Browser
) -> None:
    """The robot left at W = 30° (where repositionings dead-end): the devices panel says which
    axis is near its limit and what to do; the operator homes the robot from the console."""
    server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 30.0])
    page = browser.page
    page.goto(server.login_url("operator"))
    page.wait_for_selector(".devices [data-near-limit='1']")
    room = page.locator(".devices [data-near-limit='1']").inner_text()
    assert "W near a limit" in room and "home the robot" in room
    page.locator(".devices").get_by_role("button", name="Home the robot").click()
    dialog = page.locator("dialog.confirm[open]")  # the move is confirmed first
    assert "home pose" in dialog.inner_text()
    dialog.get_by_role("button", name="Home the robot").click()
    page.get_by_text("The robot is home").wait_for()
    page.wait_for_selector(".devices [data-near-limit='']")
    assert abs(server.ctx.rig.hexapod.q()[5]) < 1e-3
    assert browser.errors_but_the_3d_view_off() == []
