"""The console for a pathologist (issue 26), in headless Chromium at both window sizes the
console is laid out for (1366x768 and 1920x1080):

- the main flow's three steps (the patient and sample; a reference or a repositioning; the
  result) are in sight without scrolling: their headings and main controls inside the window;
- a large status says in plain words how far the sample is from its reference ("… from its
  reference — moving", "Back at its reference, within its tolerance (…): the last scan reads
  …") with its rig time, a progress bar
  and why rig time may run ahead of the clock in simulation;
- the engineering (criterion, λt, Δt, θu, TABLE II's "mean ± std") is behind an "Advanced"
  disclosure, closed by default;
- a notification about one thing is replaced when its state changes (the emergency stop's
  "stays faulted" goes when the fault is cleared), never stacked, and NO CONNECTION says
  "check that octservo is running" once;
- a field bounded as the API bounds it (read from the OpenAPI schema) refuses a value out of
  range before any request, in the form's labels and units; the API's own refusals come back
  in those labels ("Δt", "λt"), not its field names; a new try takes the old error down;
- no JavaScript error on the way.

The 3D view is off here (viser's software WebGL costs the loaded test machine seconds)."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import (
    Browser,
    LiveServer,
    choose_reference,
    chromium,
    converged_job,
    live_server,
    start_slow_job,
)

SIZES = [(1366, 768), (1920, 1080)]
#: Words of the loop's engineering, kept behind the Advanced disclosures.
ENGINEERING = (
    "Criterion",
    "λt",
    "λr",
    "Δt",
    "θu",
    "mean ± std",
    "TABLE II",
    "Most iterations",
    "consecutive scans",
    "Strategy",
)
#: The text a person sees in the three steps and the job's head (what a pathologist reads
#: first): the text nodes whose element is rendered (a closed <details>' content is not),
#: less the disclosures' own summaries (which name what they hold).
SHOWN = """() => [...document.querySelectorAll('.flow, section.job .job-head')].map(root => {
  const walk = document.createTreeWalker(root, NodeFilter.SHOW_TEXT);
  const out = [];
  for (let n = walk.nextNode(); n; n = walk.nextNode()) {
    const el = n.parentElement;
    if (el.closest('summary') || !el.checkVisibility()) continue;
    out.push(n.textContent);
  }
  return out.join('');
}).join('\\n')"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("pathologist"), viser_port=None) as s:
        yield s


@pytest.fixture(scope="module")
def reference(server: LiveServer) -> dict[str, int]:
    return prepare_reference(server, external_id="PAT-PATH-0001")


@pytest.fixture
def converged(server: LiveServer, reference: dict[str, int]) -> dict[str, Any]:
    """The rig's latest job a converged one (the console shows the latest job), from the
    robot's home (each job leaves the robot where it ended: their corrections add up)."""
    with server.client("operator") as c:
        assert c.post("/api/v1/robot/home").status_code == 200
    job = converged_job(server, reference["biopsy"], NEAR_POSE, strategy="fast")
    return {"ids": reference, "job": job}


@pytest.fixture(params=SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def browser(request: pytest.FixtureRequest) -> Iterator[Browser]:
    width, height = request.param
    with chromium(width=width, height=height) as b:
        yield b
        shown = b.page.evaluate(
            "() => [...document.querySelectorAll('.toast, .big-status, .action-message')]"
            ".map(e => e.innerText)"
        )
        print("page said:", shown, "errors:", b.errors)


def open_console(
    page: Any, server: LiveServer, ids: dict[str, int], *, patient: str = "PAT-PATH-0001"
) -> None:
    page.goto(server.login_url("operator"))
    page.wait_for_selector("section.actions[data-ready='1']")
    choose_reference(page, patient=patient, biopsy_id=ids["biopsy"], sample="wing (insect)")


def in_window(page: Any, locator: Any) -> bool:
    box = locator.bounding_box()
    size = page.viewport_size
    return (
        box is not None
        and box["x"] >= 0
        and box["y"] >= 0
        and box["x"] + box["width"] <= size["width"]
        and box["y"] + box["height"] <= size["height"]
    )


def test_the_three_steps_in_sight_the_status_in_words_the_engineering_behind_advanced(
    server: LiveServer, converged: dict[str, Any], browser: Browser
) -> None:
    page = browser.page
    ids, job = converged["ids"], converged["job"]
    open_console(page, server, ids)
    status = page.locator(".step-3 .big-status")
    page.wait_for_function(
        "() => document.querySelector('.step-3 .big-status')?.dataset.state === 'converged'"
    )
    # Each step's heading and its main control, without scrolling the page or the card.
    page.evaluate("() => document.querySelectorAll('.flow > .step').forEach(s => s.scrollTop = 0)")
    for locator in (
        page.locator(".step-1 h2"),
        page.get_by_label("Find a patient (LIMS id)"),
        page.get_by_role("button", name="Register the patient"),
        page.locator(".step-2 h2"),
        page.get_by_role("button", name="Acquire reference"),
        page.locator("section.actions").get_by_role("button", name="Reposition", exact=True),
        page.locator(".step-3 h2"),
        status,
        page.locator(".step-3 progress.rig-progress"),
    ):
        assert in_window(page, locator), (locator, locator.bounding_box(), page.viewport_size)
    # In plain words, in the units a person reads, from the job's own numbers.
    text = status.inner_text()
    # The tolerance the verdict met, then what the last scan read: not one scan as a bound.
    m = re.fullmatch(
        r"Back at its reference, within its tolerance \(([\d.]+) µm and ([\d.]+)°\): "
        r"the last scan reads ([\d.]+) µm and ([\d.]+)°",
        text,
    )
    assert m, text
    assert float(m.group(1)) == pytest.approx(job["params"]["tol_t_mm"] * 1000.0)
    assert float(m.group(2)) == pytest.approx(job["params"]["tol_r_deg"])
    assert abs(float(m.group(3)) - job["error_named"]["t_norm_um"]) <= 0.06
    assert abs(float(m.group(4)) - job["error_named"]["rotation_deg"]) <= 0.0006
    assert (
        "Patient PAT-PATH-0001 · sample “wing”" in page.locator(".step-3 .status-who").inner_text()
    )
    took = page.locator(".step-3 .status-time").inner_text()
    assert re.fullmatch(r"Took \d+ s of rig time\.", took), took
    assert "run ahead of the clock" in page.locator(".step-3 .rig-time-note").inner_text()
    # The engineering is behind the Advanced disclosures: opened, in the form's own labels
    # and units, with the job's criterion and TABLE II.
    page.wait_for_function(
        "() => document.querySelector('section.job')?.dataset.state === 'converged'"
    )
    shown = page.evaluate(SHOWN)
    assert [w for w in ENGINEERING if w in shown] == [], shown
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    page.locator("section.job summary").click()
    shown = page.evaluate(SHOWN)
    for words in (
        "Translation gain λt (1/s)",
        "Control step Δt (s)",
        "Translation tolerance (µm)",
        "Criterion: converged means",
        "mean ± std of |tx|, |ty|, |tz| (µm)",
    ):
        assert words in shown, words
    # The job's own panel names the patient and the sample, not "Servo job N".
    assert page.locator("section.job h2").inner_text() == (
        f"PAT-PATH-0001 · wing — repositioning {job['id']}"
    )

    # A running job: how far, moving, and its rig time with the time left (or that it is
    # being estimated while the error has not yet shown its rate).
    slow = start_slow_job(server, ids["biopsy"])
    try:
        page.wait_for_function(
            "() => document.querySelector('.step-3 .big-status')?.dataset.state === 'running'"
            " && Number(document.querySelector('section.job')?.dataset.iterations) >= 5",
            timeout=60_000,
        )
        live = status.inner_text()
        assert re.fullmatch(r"[\d.]+ (mm|µm) and [\d.]+° from its reference — moving", live), live
        left = page.locator(".step-3 .status-time").inner_text()
        assert re.fullmatch(r"Rig time .+ · (about .+ left|time left: estimating…)", left), left
    finally:
        with server.client("operator") as c:
            c.post(f"/api/v1/jobs/{slow['id']}/stop")
            for _ in range(200):
                if c.get(f"/api/v1/jobs/{slow['id']}").json()["state"] not in ("queued", "running"):
                    break
                time.sleep(0.05)
    page.wait_for_function(
        "() => document.querySelector('.step-3 .big-status')?.dataset.state === 'stopped'"
    )
    assert status.inner_text().startswith("Not back at its reference: ")
    assert browser.errors_but_the_3d_view_off() == []


def test_a_notification_is_replaced_when_its_state_changes(
    server: LiveServer, converged: dict[str, Any], browser: Browser
) -> None:
    page = browser.page
    open_console(page, server, converged["ids"])
    page.locator("#estop").click()
    page.locator(".toast", has_text="stays faulted").wait_for()
    page.locator(".banner-clear").click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Clear the fault").click()
    page.locator(".toast", has_text="The hexapod fault is cleared").wait_for()
    # One line about the fault: its new state, not the old one beside it.
    assert page.locator(".toast", has_text="stays faulted").count() == 0
    assert page.locator(".toast[data-key='hexapod-fault']").count() == 1
    page.wait_for_selector(".banner[data-state=clear]", state="attached")

    # The server not answering: said once, with what to do once.
    page.route("**/api/v1/devices", lambda route: route.abort())
    line = page.locator("[data-banner=fault]", has_text="NO CONNECTION")
    line.wait_for(timeout=15_000)
    words = line.inner_text().lower()
    assert words.count("check that octservo is running") == 1, words
    assert words.count("does not answer") == 1, words
    page.unroute("**/api/v1/devices")
    page.wait_for_selector(".banner[data-state=clear]", state="attached", timeout=15_000)
    errors = [
        e
        for e in browser.errors_but_the_3d_view_off()
        if "/api/v1/devices" not in e and "ERR_FAILED" not in e
    ]
    assert errors == []


def test_a_bounded_field_refuses_out_of_range_in_the_forms_words(
    server: LiveServer, converged: dict[str, Any], browser: Browser
) -> None:
    page = browser.page
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    open_console(page, server, converged["ids"])
    with server.client("viewer") as c:
        api = c.get("/openapi.json").json()["components"]["schemas"]
    gain = next(
        b
        for b in api["RepositionRequest"]["properties"]["lambda_t"]["oneOf"]
        if b.get("type") == "number"
    )
    jog_max = api["JogRequest"]["properties"]["translation_mm"]["prefixItems"][0]["maximum"]
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    lam = page.locator("input[name=lambda_t]")
    # The API's bounds, read from its schema (none were written in the page before).
    assert float(lam.get_attribute("min")) == gain["minimum"]
    assert float(lam.get_attribute("max")) == gain["maximum"]
    lam.fill(str(gain["maximum"] * 10))
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    refused = page.locator("section.actions .action-message")
    refused.get_by_text("Not sent:").wait_for()
    text = refused.inner_text()
    assert "Translation gain λt must be between 0.001 1/s and 100 1/s" in text, text
    assert "body." not in text and "lambda_t" not in text
    assert page.locator("dialog.confirm[open]").count() == 0
    assert not any(u.endswith("/reposition") for u in posts)

    # The API's own refusal (λt Δt too large for the rig) in the form's labels.
    lam.fill("3")
    page.locator("input[name=control_step_s]").fill("1")
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Reposition").click()
    error = page.locator("section.actions .action-message .remedy")
    error.get_by_text("Could not start the repositioning").wait_for()
    text = error.inner_text()
    assert "Not sent" not in text  # the old error went with the new try
    assert "λt · Δt" in text and "control_step_s" not in text and "lambda_t" not in text, text

    # The jog step: bounded as the API's JogRequest, refused before the confirmation.
    step = page.locator(".devices").get_by_label("jog step")
    assert float(step.get_attribute("max")) == jog_max
    step.fill(str(jog_max * 5))
    page.locator(".devices").get_by_role("button", name="Jog +").click()
    why = page.locator(".devices .jog-why")
    why.get_by_text("Jog step must be").wait_for()
    assert "body." not in why.inner_text()
    assert page.locator("dialog.confirm[open]").count() == 0
    assert not any(u.endswith("/robot/jog") for u in posts)
    errors = [e for e in browser.errors_but_the_3d_view_off() if "422" not in e]
    assert errors == []


def _rewrite(page: Any, pattern: str, change: Any, method: str = "GET") -> None:
    """Answer the page's ``method`` requests to ``pattern`` with the server's JSON changed by
    ``change`` (what the server-side helpers add: a reference's quality, a job's warnings, a
    state); other requests go through as they are."""

    def handle(route: Any) -> None:
        if route.request.method != method:
            route.continue_()
            return
        response = route.fetch()
        data = response.json()
        route.fulfill(response=response, json=change(data))

    page.route(pattern, handle)


@pytest.mark.parametrize(
    ("state", "reason", "shown"),
    [
        ("settled", "back within its 95 % bound, above 5 µm", "settled"),
        ("paused_for_service", None, "other"),
        ("stopped", "stopped by operator#1", "stopped"),
    ],
)
def test_a_settled_or_unknown_end_is_shown_as_such(
    server: LiveServer,
    converged: dict[str, Any],
    browser: Browser,
    state: str,
    reason: str | None,
    shown: str,
) -> None:
    """A job state the server adds: ``settled`` in amber with its reason; an orderly stop
    with how to go on; one this console does not know said neutrally, as the API words it,
    and never followed as if live."""
    page = browser.page
    job_id = converged["job"]["id"]

    def as_state(data: Any) -> Any:
        for job in data.get("items", [data]):
            if job.get("id") == job_id:
                job.update(state=state, reason=reason)
        return data

    _rewrite(page, "**/api/v1/jobs?*", as_state)
    _rewrite(page, f"**/api/v1/jobs/{job_id}", as_state)
    open_console(page, server, converged["ids"])
    status = page.locator(".step-3 .big-status")
    page.wait_for_function(
        "s => document.querySelector('.step-3 .big-status')?.dataset.state === s", arg=shown
    )
    text = status.inner_text()
    if state == "settled":
        assert text.startswith("Settled near its reference: "), text
        assert "95 % bound" in page.locator(".step-3 .status-reason").inner_text()
        colour = status.evaluate("e => getComputedStyle(e).backgroundColor")
        assert colour == "rgb(255, 241, 204)"  # amber, as a stop: not the green of converged
    elif state == "stopped":  # an orderly stop says how to go on
        assert text.startswith("Not back at its reference: "), text
        said = page.locator(".step-3 .status-reason").inner_text()
        assert said.startswith("Stopped by operator#1.") and "press Reposition again" in said, said
    else:
        assert text.startswith("Paused_for_service: "), text
        assert "Back at" not in text and "moving" not in text
    assert page.locator("section.job").get_attribute("data-state") == state
    assert browser.errors_but_the_3d_view_off() == []


def test_a_poor_reference_and_a_jobs_warnings_are_said(
    server: LiveServer, converged: dict[str, Any], browser: Browser
) -> None:
    """The Biopsy's ``reference_quality`` (its warning, "Take it again") after an acquisition
    and the job's ``warnings`` at its start, as the server words them."""
    page = browser.page
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    poor = {
        "ok": False,
        "surface_points": 316,
        "coverage_ratio": 0.42,
        "fragments": 3,
        "warning": "the scan segmented 42 % of what this sample showed before",
    }
    _rewrite(
        page,
        "**/api/v1/samples/*/biopsies",
        lambda b: {**b, "reference_quality": {**(b.get("reference_quality") or {}), **poor}},
        "POST",
    )
    near = "the robot is 0.4 mm from its X travel limit"
    _rewrite(page, "**/api/v1/biopsies/*/reposition", lambda j: {**j, "warnings": [near]}, "POST")
    # A patient of its own: the references taken again here stay out of the others' lists.
    patient = f"PAT-POOR-{page.viewport_size['width']}"
    ids = prepare_reference(server, external_id=patient)
    open_console(page, server, ids, patient=patient)
    page.get_by_role("button", name="Acquire reference").click()
    box = page.locator(".action-warning [data-warning=quality]")
    box.wait_for(timeout=60_000)
    text = box.inner_text()
    assert "42 % of what this sample showed before" in text and "in 3 pieces" in text, text
    n = sum(u.endswith("/biopsies") for u in posts)
    with page.expect_response(
        lambda r: r.url.endswith("/biopsies") and r.request.method == "POST", timeout=60_000
    ):
        box.get_by_role("button", name="Take it again").click()
    page.locator(".action-warning [data-warning=quality]").wait_for(timeout=60_000)
    assert sum(u.endswith("/biopsies") for u in posts) == n + 1

    with server.client("operator") as c:
        place = {"translation_mm": list(NEAR_POSE[:3]), "rotation_deg": list(NEAR_POSE[3:])}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Reposition").click()
    page.locator(".step-3 .status-warnings li", has_text="X travel limit").wait_for()
    page.locator(".toast", has_text="X travel limit").wait_for()
    page.wait_for_function(
        "() => !['running', 'queued']"
        ".includes(document.querySelector('section.job')?.dataset.state)",
        timeout=60_000,
    )
    # The 3D view is off here: the console's follow-up for it answers 409 ("no-scene").
    off = ("/api/v1/scene/followup", "409 (Conflict)")
    assert [e for e in browser.errors_but_the_3d_view_off() if not any(o in e for o in off)] == []
