"""The console a pathologist and an operator can trust (issue 12, points 1-6; issue 10,
point 7), in headless Chromium at a laptop's 1366x768:

- the E-STOP sits in the header's own slot (never over data) and the fault banner is at the
  top of every page, visible without scrolling, with the action that clears it and who may;
- every axis's room to its limits on the console and the monitoring page;
- a job's verdict with its convergence criterion beside it, errors in µm and poses in mm,
  every pose labelled an estimate (the simulator's placement labelled the true one);
- a job failed at the workspace says what to do and offers to home the robot;
- moves are confirmed (put back, reposition, home, jog, go to a biopsy's pose) and a
  cancelled one sends nothing; the given pose is six labelled fields on two rows;
- records: nothing chosen for the user, a patient search, thumbnails, one point count;
- a reference taken near a limit warns in words with the room left.

The 3D view is off here (viser's software WebGL costs the loaded test machine seconds)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import (
    Browser,
    LiveServer,
    choose_reference,
    chromium,
    converged_job,
    live_server,
    run_job,
)

W, H = 1366, 768


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("trust"), viser_port=None) as s:
        yield s


@pytest.fixture
def browser(server: LiveServer) -> Iterator[Browser]:
    server.ctx.rig.hexapod.clear_fault()
    server.ctx.rig.hexapod.move_absolute(np.zeros(6))
    with chromium(width=W, height=H) as b:
        yield b
        print(
            "page said:",
            b.page.evaluate(
                "() => [...document.querySelectorAll('.error, .toast, .state, .remedy, .banner')]"
                ".map(e => e.innerText)"
            ),
            "errors:",
            b.errors,
        )


def in_viewport(page: Any, selector: str) -> dict[str, float]:
    """The element's box, asserted to lie wholly inside the window without scrolling."""
    box = page.locator(selector).first.bounding_box()
    assert box is not None, selector
    assert box["y"] >= 0 and box["y"] + box["height"] <= H, (selector, box)
    assert box["x"] >= 0 and box["x"] + box["width"] <= W, (selector, box)
    return box  # type: ignore[no-any-return]


def confirm(page: Any, name: str) -> str:
    dialog = page.locator("dialog.confirm[open]")
    text = dialog.inner_text()
    dialog.get_by_role("button", name=name).click()
    return text  # type: ignore[no-any-return]


def test_estop_slot_and_fault_banner_on_every_page(server: LiveServer, browser: Browser) -> None:
    page = browser.page
    page.goto(server.login_url("operator"))
    page.get_by_role("heading", name="Patients, samples, biopsies").wait_for()
    estop = in_viewport(page, "#estop")
    main_top = page.locator("#main").bounding_box()["y"]
    assert estop["y"] + estop["height"] <= main_top  # in the header's slot, above all data
    # Every axis's room to its limits on the console.
    assert page.locator(".devices table.workspace tr[data-axis]").count() == 6
    assert page.locator(".banner [data-banner]").count() == 0  # nothing wrong: no banner

    page.locator("#estop").click()
    banner = page.locator("[data-banner=fault]")
    banner.wait_for()
    in_viewport(page, "[data-banner=fault]")
    in_viewport(page, ".banner-clear")
    text = banner.inner_text()
    assert "HEXAPOD FAULT" in text and "an operator or admin may" in text
    assert "clear the fault" in text
    said = banner.locator("span").first.inner_text()  # the hexapod's phrase, as a sentence
    assert said[0].isupper() and said.startswith("Stopped by operator."), said

    # The monitoring page, as a viewer: the same banner, the button refused with a reason.
    page.get_by_role("button", name="Sign out").click()
    page.get_by_label("token").fill(server.tokens["viewer"])
    page.get_by_role("button", name="Sign in").click()
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.locator("[data-banner=fault]").wait_for()
    in_viewport(page, "[data-banner=fault]")
    assert "you are signed in as viewer" in page.locator("[data-banner=fault]").inner_text()
    clear = page.locator(".banner-clear")
    assert clear.is_disabled() and "operator" in (clear.get_attribute("title") or "")
    assert page.locator(".devices table.workspace tr[data-axis]").count() == 6

    # Back as an operator: the banner's button clears the fault and the banner goes.
    page.get_by_role("button", name="Sign out").click()
    page.get_by_label("token").fill(server.tokens["operator"])
    page.get_by_role("button", name="Sign in").click()
    # Clearing lets the robot move again: confirmed first, and a cancel leaves the fault.
    page.locator(".banner-clear").click()
    assert "accepts moves again" in confirm(page, "Cancel")
    page.wait_for_timeout(300)
    assert server.ctx.rig.hexapod.fault is not None
    page.locator(".banner-clear").click()
    assert "Stopped by operator." in confirm(page, "Clear the fault")
    page.wait_for_selector(".banner[data-state=clear]", state="attached")
    assert server.ctx.rig.hexapod.fault is None

    # An axis at its limit: a warning on the monitoring page too, with Home.
    server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 30.0])
    page.goto(server.url + "/#/monitor")
    warn = page.locator("[data-banner=warn]")
    warn.wait_for()
    in_viewport(page, "[data-banner=warn]")
    assert "W is 0.0 ° from its limit" in warn.inner_text()
    assert page.locator(".devices tr[data-axis=W][data-near='1']").count() == 1
    page.locator(".banner-home").click()
    assert "home pose" in confirm(page, "Home the robot")
    page.wait_for_selector(".banner[data-state=clear]", state="attached")
    assert abs(server.ctx.rig.hexapod.q()[5]) < 1e-3


def test_verdict_with_its_criterion_in_one_unit_per_quantity(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-VERDICT")
    job = run_job(server, ids["biopsy"], NEAR_POSE, method="pca", strategy="paper")
    page = browser.page
    page.goto(server.login_url("viewer"))
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.goto(f"{server.url}/#/jobs/{job['id']}")
    criterion = page.locator("section.job .criterion")
    criterion.get_by_text("Measured:").wait_for()
    text = criterion.inner_text()
    # The job's own criterion (pca: the mean of 5 norms, 20 µm and 0.3°), beside the verdict.
    assert "Criterion: converged means the mean of the last 5 error norms" in text
    assert "|t| ≤ 20.0 µm and |θu| ≤ 0.300°" in text and "and the last one too" in text
    assert "mean of the last 5" in text
    state_box = page.locator("section.job .state").bounding_box()
    # Right under the verdict, in its Advanced part (open on a job's page) under its summary.
    summary = page.locator("section.job .job-advanced summary").bounding_box()
    assert 0 <= summary["y"] - (state_box["y"] + state_box["height"]) < 40
    assert 0 <= criterion.bounding_box()["y"] - (summary["y"] + summary["height"]) < 40
    # Errors in µm, poses in mm, each pose labelled an estimate.
    errors = page.locator("table.table2.errors thead").inner_text()
    poses = page.locator("table.table2.poses thead").inner_text()
    assert "tx (µm)" in errors and "mm" not in errors
    assert "tx (mm)" in poses and "µm" not in poses
    rows = page.locator("table.table2.poses tbody th").all_inner_texts()
    assert rows == [
        "reference pose (estimate)",
        "initial pose (estimate)",
        "reached pose (estimate)",
    ]
    final = [float(v) for v in page.locator("tr[data-row='final error'] td").all_inner_texts()[:3]]
    np.testing.assert_allclose(final, np.asarray(job["error"][:3]) * 1000, atol=0.06)
    assert page.locator("canvas.chart[data-dof=tx]").get_attribute("data-unit") == "µm"
    assert page.locator("canvas.chart[data-dof=θux]").get_attribute("data-unit") == "°"


def test_workspace_failure_says_what_to_do_and_offers_home(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-LIMIT")
    server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 30.0])
    job = run_job(server, ids["biopsy"], (*NEAR_POSE[:5], NEAR_POSE[5] + 4.0))
    assert job["state"] == "failed" and "workspace" in job["reason"]
    page = browser.page
    page.goto(server.login_url("operator"))
    page.goto(f"{server.url}/#/jobs/{job['id']}")
    remedy = page.locator(".job-remedy .remedy[data-remedy=workspace]")
    remedy.wait_for()
    assert "What to do: Home the robot, re-mount the sample" in remedy.inner_text()
    remedy.get_by_role("button", name="Home the robot").click()
    assert "Every axis goes back to 0" in confirm(page, "Home the robot")
    page.get_by_text("The robot is home").wait_for()
    np.testing.assert_allclose(server.ctx.rig.hexapod.q(), 0.0, atol=1e-3)


def test_moves_are_confirmed_and_a_cancel_sends_nothing(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-CONFIRM")
    page = browser.page
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.goto(server.login_url("operator"))
    page.wait_for_selector("section.actions[data-ready='1']")
    choose_reference(page, patient="PAT-CONFIRM", biopsy_id=ids["biopsy"])

    # The given pose: six labelled fields, t on one row and θu on the next.
    page.get_by_label("Where").select_option("given")
    boxes = [
        page.get_by_label(c, exact=True).bounding_box()
        for c in ("t x (mm)", "t y (mm)", "t z (mm)", "θu x (°)", "θu y (°)", "θu z (°)")
    ]
    assert len({round(b["y"]) for b in boxes[:3]}) == 1
    assert len({round(b["y"]) for b in boxes[3:]}) == 1 and boxes[3]["y"] > boxes[0]["y"]
    page.get_by_label("t x (mm)", exact=True).fill("4.2")

    before = len(posts)
    page.locator("form.action").get_by_role("button", name="Put the sample back").click()
    assert "True placement" in page.locator("dialog.confirm[open]").inner_text()
    assert "t = (4.200," in page.locator("dialog.confirm[open]").inner_text()
    confirm(page, "Cancel")
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    assert "Reference pose (estimate)" in confirm(page, "Cancel")
    page.locator(".devices").get_by_role("button", name="Jog +").click()
    confirm(page, "Cancel")
    page.locator(".devices").get_by_role("button", name="Home the robot").click()
    confirm(page, "Cancel")
    page.wait_for_timeout(300)
    assert [u for u in posts[before:] if "/api/v1/" in u] == []  # nothing was sent

    # Confirmed, they move: a jog, then back to the biopsy's stored axes.
    q0 = server.ctx.rig.hexapod.q().copy()
    page.locator(".devices").get_by_label("jog along").select_option("5")  # θu z
    page.locator(".devices").get_by_label("jog step").fill("1")
    page.locator(".devices").get_by_role("button", name="Jog +").click()
    confirm(page, "Jog")
    page.get_by_text("Jogged θu z by 1 °.").wait_for()
    assert server.ctx.rig.hexapod.q()[5] == pytest.approx(q0[5] + 1.0, abs=0.01)
    line = page.locator(f".biopsy-line[data-biopsy='{ids['biopsy']}']")
    line.get_by_role("button", name="Move the robot to this pose").click()
    assert "Commanded axes" in confirm(page, "Move the robot")
    page.get_by_text(f"The robot is at biopsy {ids['biopsy']}'s pose.").wait_for()
    with server.client("viewer") as c:
        stored = c.get(f"/api/v1/biopsies/{ids['biopsy']}").json()["robot_q"]
    np.testing.assert_allclose(server.ctx.rig.hexapod.q(), stored, atol=1e-3)


def test_records_choose_nothing_search_thumbnails_one_count_and_a_limit_warning(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-REC-0001")
    prepare_reference(server, external_id="PAT-REC-0002")
    page = browser.page
    page.goto(server.login_url("operator"))
    page.get_by_role("button", name="PAT-REC-0001").wait_for()
    assert page.locator("button.choice[aria-pressed=true]").count() == 0  # nothing chosen
    assert page.locator("input[name=reference]:checked").count() == 0
    assert page.get_by_text("Choose a sample.").is_visible()
    page.get_by_label("Find a patient (LIMS id)").fill("rec-0002")
    shown = page.locator("ul[aria-label=patients] button .choice-id").all_inner_texts()
    assert shown == ["PAT-REC-0002"]
    meta = page.locator("ul[aria-label=patients] button .choice-meta").all_inner_texts()
    assert len(meta) == 1 and meta[0].startswith("registered ")  # when, on the button
    page.get_by_label("Find a patient (LIMS id)").fill("")

    page.get_by_role("button", name="PAT-REC-0001").click()
    page.get_by_role("button", name="wing (insect)").click()
    assert page.locator("input[name=reference]:checked").count() == 0  # still the user's pick
    # Reposition is off until a reference is chosen, and says why in words, not a tooltip.
    why = page.locator("section.actions .why-not")
    assert "choose a reference biopsy" in why.inner_text()
    page.get_by_label(f"reference {ids['biopsy']}").check()
    page.wait_for_function("() => !document.querySelector('section.actions .why-not').textContent")
    assert page.get_by_role("button", name="Reposition", exact=True).is_enabled()
    line = page.locator(f".biopsy-line[data-biopsy='{ids['biopsy']}']")
    thumb = line.locator("img.thumb")
    page.wait_for_function("el => el.complete && el.naturalWidth > 0", arg=thumb.element_handle())
    assert "axis=surface" in (thumb.get_attribute("src") or "")
    with server.client("viewer") as c:
        n = c.get(f"/api/v1/biopsies/{ids['biopsy']}").json()["n_points"]
    text = line.inner_text()
    assert f"{n} surface points" in text and "acquired " in text and "by operator-test" in text
    assert "PCA ratios" not in text

    # The sample's notes: typed, saved (PATCH), there again after a reload.
    page.get_by_label("Sample notes").fill("fixed in formalin; look at the left vein")
    page.get_by_role("button", name="Save the notes").click()
    page.get_by_text("Saved ").wait_for()
    with server.client("lims") as c:
        assert c.get(f"/api/v1/samples/{ids['sample']}").json()["notes"] == (
            "fixed in formalin; look at the left vein"
        )
    page.reload()
    page.get_by_role("button", name="PAT-REC-0001").click()
    page.get_by_role("button", name="wing (insect)").click()
    assert page.get_by_label("Sample notes").input_value() == (
        "fixed in formalin; look at the left vein"
    )

    # A reference taken with W 1.5° from its limit: the warning in words, with Home.
    server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 28.5])
    with server.client("operator") as c:  # the sample back in view where the reference was
        c.post(
            "/api/v1/sim/placement",
            json={"translation_mm": [4.0, 4.5, 1.0], "rotation_deg": [0.0, 0.0, 10.0]},
        )
    page.get_by_role("button", name="Acquire reference").click()
    warning = page.locator(".action-warning .remedy")
    warning.wait_for()
    words = warning.inner_text()
    assert "W = 28.50° is 1.50° from its limit 30°" in words and "home the robot" in words
    assert warning.get_by_role("button", name="Home the robot").is_visible()
    page.get_by_text("taken near a limit: W 1.5 ° left for repositioning").wait_for()


def test_viewer_opens_on_the_surface_with_a_depth_axis_and_an_overlay(
    server: LiveServer, browser: Browser
) -> None:
    ids = prepare_reference(server, external_id="PAT-VIEWER")
    # Tolerances the estimate's noise cannot miss: the follow-up is what this test is about.
    job = converged_job(server, ids["biopsy"], NEAR_POSE, tol_t_mm=0.005, tol_r_deg=0.05)
    page = browser.page
    page.goto(server.login_url("viewer"))
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.goto(f"{server.url}/#/biopsies/{job['followup_biopsy_id']}")
    ref = page.locator("img.slice-img[data-role=reference]")
    ref.and_(page.locator("[data-loaded]")).wait_for()
    assert ref.get_attribute("data-axis") == "surface"  # the surface seen from above

    # The grey level's dB scale beside each image: the simulator's window, 0 dB named.
    db = page.locator("figure.slice .scale-db").first
    assert db.get_attribute("data-db") == "-10.0,60.0" or db.get_attribute("data-db") == "-10,60"
    ticks = db.locator(".tick").all_inner_texts()
    assert ticks[0] == "-10" and ticks[-1] == "60" and "0" in ticks
    words = db.inner_text()
    assert "dB" in words and "0 dB: the simulated scanner's nominal noise floor" in words

    # The follow-up on the reference, aligned by the residual pose the page states.
    fu = job["followup_biopsy_id"]
    overlay = page.locator("figure.overlay-fig")
    overlay.and_(page.locator("[data-composed]")).wait_for()
    assert f"/biopsies/{fu}/comparison/slices?axis=surface&view=overlay" in (
        overlay.get_attribute("data-composed") or ""
    )
    with server.client("viewer") as c:
        cmp = c.get(f"/api/v1/biopsies/{fu}/comparison").json()
    pose = overlay.locator("p.alignment")
    pose.get_by_text("Aligned by the residual pose").wait_for()
    stated = [float(v) for v in (pose.get_attribute("data-pose") or "").split(",")]
    np.testing.assert_allclose(stated, cmp["residual_error"])
    t_um = ", ".join(f"{1000 * x:.1f}" for x in cmp["residual_error"][:3])
    assert f"t = ({t_um}) µm" in pose.inner_text().replace("−", "-")
    overlay.get_by_label("Compare").select_option("difference")
    page.wait_for_selector("figure.overlay-fig[data-composed*='view=difference']")
    diff = overlay.locator(".scale-diff")
    assert diff.locator(".tick").all_inner_texts() == ["−20", "−10", "0", "+10", "+20"]
    assert "Follow-up − reference (dB" in diff.inner_text()

    # The distance-coloured follow-up with its legend in µm (the comparison's colour scale).
    dist = page.locator("figure.distance-fig")
    dist.and_(page.locator("[data-loaded]")).wait_for()
    legend = dist.locator(".scale-viridis")
    top_um = 1000 * cmp["colour_scale_mm"]
    assert float(legend.get_attribute("data-scale-um") or 0) == pytest.approx(top_um)
    assert legend.locator(".tick").all_inner_texts()[0] in ("0", "0.0")
    assert "Distance to the reference (µm)" in legend.inner_text()
    assert f"yellow {top_um:.1f} µm or more" in legend.inner_text()

    # En face at a depth: it opens at the reference's surface, not mid-depth (speckle).
    with server.client("viewer") as c:
        b = c.get(f"/api/v1/biopsies/{ids['biopsy']}").json()
    grid = b["device_settings"]
    nz, dz_mm = grid["shape_xyz"][2], grid["voxel_size_um"][2] / 1000
    page.get_by_label("View").select_option("enface")
    page.wait_for_selector("img.slice-img[data-role=reference][data-axis=enface]")
    index = int(ref.get_attribute("data-index") or -1)
    assert index == int(b["T_oct_sample"][2][3] / dz_mm) and index != nz // 2
    assert page.locator(".depth-axis:visible").count() == 0  # no depth axis en face

    # A B-scan: a depth axis in mm beside it, from 0 to the field of view's depth.
    page.get_by_label("View").select_option("y")
    axis = page.locator("figure.slice .depth-axis").first
    axis.wait_for()
    ticks = axis.locator(".tick").all_inner_texts()
    assert "depth (mm)" in axis.inner_text() and ticks[0] == "0.00"
    assert float(ticks[-1]) <= nz * dz_mm


def test_a_patient_registered_before_the_list_arrives_stays_listed_and_chosen(
    server: LiveServer, browser: Browser
) -> None:
    """The patient list's first answer held back until a patient is registered (a loaded
    server's slow GET): the late, older list neither hides nor unchooses the new patient."""
    prepare_reference(server, external_id="PAT-SLOW-0001")
    with server.client("operator") as c:  # the list as it was before the registration
        before = c.get("/api/v1/patients?limit=1000").text
    assert "PAT-SLOW-0001" in before
    page = browser.page
    held: list[Any] = []
    page.route("**/api/v1/patients?limit=1000", held.append)  # answered later, by hand
    page.goto(server.login_url("operator"))
    page.get_by_label("LIMS patient id").fill("PAT-SLOW-0002")
    page.get_by_role("button", name="Register the patient").click()
    page.get_by_role("button", name="PAT-SLOW-0002").wait_for()
    page.get_by_role("heading", name="Samples of PAT-SLOW-0002").wait_for()
    assert len(held) == 1
    held[0].fulfill(status=200, content_type="application/json", body=before)
    page.get_by_role("button", name="PAT-SLOW-0001").wait_for()
    assert page.get_by_role("button", name="PAT-SLOW-0002").get_attribute("aria-pressed") == "true"
    assert page.get_by_role("heading", name="Samples of PAT-SLOW-0002").is_visible()


def test_a_new_repositioning_sets_the_last_verdict_aside_while_it_starts(
    server: LiveServer, browser: Browser
) -> None:
    """Between Reposition and the API's 202 (held back here), the panel says a job is
    starting instead of showing the previous job's verdict as if it were the new one's."""
    ids = prepare_reference(server, external_id="PAT-START-0001")
    first = run_job(server, ids["biopsy"], NEAR_POSE)
    assert first["state"] == "converged", first
    page = browser.page
    page.goto(server.login_url("operator"))
    panel = page.locator(f"section.job[data-job-id='{first['id']}']")
    panel.get_by_text("Converged").first.wait_for()
    choose_reference(page, patient="PAT-START-0001", biopsy_id=ids["biopsy"])
    held: list[Any] = []
    page.route(f"**/api/v1/biopsies/{ids['biopsy']}/reposition", held.append)
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    confirm(page, "Reposition")
    page.get_by_text(f"Starting a repositioning to reference {ids['biopsy']}…").wait_for()
    assert len(held) == 1 and not panel.is_visible()  # the old verdict is not on the screen
    held[0].continue_()
    page.locator("section.job[data-job-id]").first.wait_for()
    new_id = page.locator("section.job[data-job-id]").first.get_attribute("data-job-id")
    assert new_id is not None and int(new_id) > first["id"]
    assert not page.get_by_text("Starting a repositioning").is_visible()
    # Refused (here a 503 the server did not send): the last job comes back, with the reason.
    latest = page.locator(f"section.job[data-job-id='{new_id}']")
    latest.get_by_text("Converged").first.wait_for()
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    confirm(page, "Reposition")
    page.get_by_text(f"Starting a repositioning to reference {ids['biopsy']}…").wait_for()
    problem = '{"type": "about:blank", "title": "rig unavailable", "status": 503, "detail": "x"}'
    held[1].fulfill(status=503, content_type="application/problem+json", body=problem)
    page.get_by_text("Could not start the repositioning").wait_for()
    assert latest.is_visible() and not page.get_by_text("Starting a repositioning").is_visible()
