"""What a new user found misleading in the console (issue 12, points 1-3 and 5), in
headless Chromium at a laptop's 1366x768:

- the reposition form's tolerance notes give the default that applies to the chosen
  strategy and method, in the field's unit, from the API's schema (``ServoParams``'s own);
- a job's progress line gives the rig time (labelled, compute in brackets) and the same
  iteration number as the charts' x axis;
- each error figure says what it is of (the loop's last scan, the follow-up scan, the
  components' absolute values, ICP's fit, the 20 µm distance threshold);
- the distance map's legend names viridis's colours and the rule that set its top;
- notifications never cover the charts or the 3D panel, which is wide enough for viser's
  desktop layout (its control panel minimised);
- small things: an unknown biopsy says so without "Loading…", the comparison's B-scan has
  its depth axis, the reference's and the follow-up's images are level.

The 3D view is off here but in the one test about it (slow: viser's software WebGL)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import Browser, LiveServer, chromium, converged_job, live_server, run_job

from server.servo.loop import ServoParams

W, H = 1366, 768


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("labels"), viser_port=None) as s:
        yield s


@pytest.fixture
def browser(server: LiveServer) -> Iterator[Browser]:
    with chromium(width=W, height=H) as b:
        yield b
        print("page errors:", b.errors)


def test_the_schema_states_each_strategy_and_methods_default_tolerances(
    server: LiveServer,
) -> None:
    with server.client(None) as c:
        props = c.get("/openapi.json").json()["components"]["schemas"]["RepositionRequest"][
            "properties"
        ]
    for which, name in enumerate(("tol_t_mm", "tol_r_deg")):
        table = props[name]["x-default-by-strategy"]
        for strategy in ("fast", "paper"):
            for method in ("pca+icp", "pca"):
                expected = ServoParams(method=method, strategy=strategy).tolerances()[which]
                assert table[strategy][method] == pytest.approx(expected)
                assert f"{expected:g} ({method})" in props[name]["description"]


def test_tolerance_notes_follow_the_strategy_and_method_in_the_fields_unit(
    server: LiveServer, browser: Browser
) -> None:
    page = browser.page
    page.goto(server.login_url("lims"))
    page.wait_for_selector("section.actions[data-ready='1']")
    hint_t = page.locator("#hint-tol_t_mm")
    hint_r = page.locator("#hint-tol_r_deg")
    # What the API runs for an empty body, read from its schema (one set of defaults).
    with server.client("viewer") as c:
        props = c.get("/openapi.json").json()["components"]["schemas"]["RepositionRequest"]
    props = props["properties"]
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    assert page.locator("select[name=strategy]").input_value() == props["strategy"]["default"]
    assert page.locator("select[name=method]").input_value() == props["method"]["default"]
    cases = [("fast", "pca+icp"), ("paper", "pca+icp"), ("paper", "pca"), ("fast", "pca")]
    for strategy, method in cases:
        page.locator("select[name=strategy]").select_option(strategy)
        page.locator("select[name=method]").select_option(method)
        t_mm, r_deg = ServoParams(method=method, strategy=strategy).tolerances()
        words_t, words_r = hint_t.inner_text(), hint_r.inner_text()
        assert f"empty: {1000 * t_mm:.1f} µm" in words_t, (strategy, method, words_t)
        assert f"empty: {r_deg:.3f}°" in words_r, (strategy, method, words_r)
        assert method in words_t and ("paper's" if strategy == "paper" else "fast") in words_t
        assert float(hint_t.get_attribute("data-default") or 0) == pytest.approx(1000 * t_mm)
        assert "0.002" not in words_t and "(pca)" not in words_t  # no mm from the API's text
        # The paper's verdict settings do nothing for the fast strategy: off, and said why.
        for name in ("k_converged", "k_diverging"):
            off = page.locator(f"#field-{name}").is_disabled()
            assert off == (strategy == "fast"), (name, strategy)
            words = page.locator(f"#hint-{name}").inner_text()
            assert ("paper's strategy only" in words) == (strategy == "fast"), (name, words)
    assert browser.errors_but_the_3d_view_off() == []


def test_a_jobs_numbers_say_what_they_are(server: LiveServer, browser: Browser) -> None:
    ids = prepare_reference(server, external_id="PAT-LABELS")
    job = converged_job(server, ids["biopsy"], NEAR_POSE, strategy="fast")
    with server.client("viewer") as c:
        rows = c.get(f"/api/v1/jobs/{job['id']}/trace").json()["rows"]
        fu = job["followup_biopsy_id"]
        cmp = c.get(f"/api/v1/biopsies/{fu}/comparison").json()
    last = rows[-1]
    page = browser.page
    page.goto(server.login_url("viewer"))
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.goto(f"{server.url}/#/jobs/{job['id']}")
    progress = page.locator("section.job p.progress")
    page.wait_for_selector(f"section.job[data-iterations='{len(rows)}']")

    # The rig time a person waits, labelled, the compute time in brackets; the iteration as
    # the charts number it.
    text = progress.inner_text()
    assert f"rig time {last['rig_time_s']:.1f} s (compute {last['time_s']:.1f} s)" in text, text
    chart = page.locator("canvas.chart[data-dof=tx]")
    assert progress.get_attribute("data-iteration") == chart.get_attribute("data-last-x")
    assert text.startswith(f"iteration {last['iteration']} ·")

    # The verdict's figure is the loop's last scan's; TABLE II's spread is of components.
    criterion = page.locator("section.job .criterion").inner_text()
    assert f"the loop's last scan (iteration {last['iteration']}): |t| = " in criterion
    head = page.locator("table.table2.errors thead").inner_text()
    assert "mean ± std of |tx|, |ty|, |tz| (µm)" in head and "|t| mean" not in head
    assert "absolute values" in page.locator("table.table2.errors caption").inner_text()

    # The viewer's figures: of the follow-up scan, ICP's fit, the 20 µm threshold named.
    page.goto(f"{server.url}/#/biopsies/{fu}")
    stats = page.locator(".comparison dl")
    stats.wait_for()
    words = stats.inner_text()
    assert "Residual norms of the follow-up scan |t|, |θu|" in words
    assert "Unchanged: that distance within 20 µm" in words and "no re-alignment" in words
    fu_caption = page.locator("figure.slice:has(img[data-role=follow-up]) figcaption")
    assert "ICP fit to the reference: " in fu_caption.inner_text()
    assert "of its surface matched" not in fu_caption.inner_text()

    # The legend: viridis's colours by name, the rule that set its top from the data.
    legend = page.locator("figure.distance-fig .scale-viridis")
    legend.wait_for()
    said = legend.inner_text()
    assert "purple 0 µm" in said and "dark blue" not in said
    by_p95 = abs(cmp["colour_scale_mm"] - cmp["distances"]["p95_mm"]) < 1e-9
    assert legend.get_attribute("data-rule") == ("p95" if by_p95 else "floor")
    p95 = f"{1000 * cmp['distances']['p95_mm']:.1f} µm"
    if by_p95:
        assert f"at the 95th percentile of the distances ({p95})" in said
    else:
        assert f"floor, {1000 * cmp['colour_scale_mm']:.1f} µm" in said and p95 in said
    # Both rules' words, from the page's own module.
    rules = page.evaluate(
        """async () => {
          const { scaleRule } = await import('/console/js/biopsy.js');
          const d = (p95) => ({ colour_scale_mm: Math.max(p95, 0.02), distances: { p95_mm: p95 } });
          return [scaleRule(d(0.035)), scaleRule(d(0.004))];
        }"""
    )
    assert rules[0] == "Yellow starts at the 95th percentile of the distances (35.0 µm)."
    assert rules[1].startswith("Yellow starts at the scale's floor, 20.0 µm: the 95th percentile")
    assert "(4.0 µm) is below it" in rules[1]

    # A B-scan: the comparison's image has its depth axis too; both images are level.
    page.get_by_label("View").select_option("y")
    page.locator("figure.overlay-fig .depth-axis").wait_for()
    ref_img = page.locator("img.slice-img[data-role=reference]").bounding_box()
    fu_img = page.locator("img.slice-img[data-role=follow-up]").bounding_box()
    assert ref_img and fu_img and abs(ref_img["y"] - fu_img["y"]) < 1
    assert browser.errors_but_the_3d_view_off() == []


def intersection(a: dict[str, float], b: dict[str, float]) -> dict[str, float] | None:
    x0, y0 = max(a["x"], b["x"]), max(a["y"], b["y"])
    x1 = min(a["x"] + a["width"], b["x"] + b["width"])
    y1 = min(a["y"] + a["height"], b["y"] + b["height"])
    if x1 <= x0 or y1 <= y0:
        return None
    return {"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0}


def test_notifications_cover_no_chart_and_no_3d_panel(server: LiveServer, browser: Browser) -> None:
    ids = prepare_reference(server, external_id="PAT-TOASTS")
    run_job(server, ids["biopsy"], NEAR_POSE, strategy="fast")
    page = browser.page
    page.goto(server.login_url("operator"))
    page.wait_for_selector("section.actions[data-ready='1']")
    page.wait_for_selector("section.job[data-iterations]")  # the latest job, with its charts
    scene = page.locator("section.scene-panel")
    scene.wait_for()
    # Wide enough for viser's desktop layout (below 576 px its panel opens over the cloud).
    assert (scene.bounding_box() or {}).get("width", 0) >= 600
    for _ in range(3):  # three placements: one line about them, replaced (issue 26)
        name = "Put the sample back"
        page.locator("form.action").get_by_role("button", name=name).click()
        page.locator("dialog.confirm[open]").get_by_role("button", name=name).click()
        page.wait_for_function("() => document.querySelectorAll('#toasts .toast').length > 0")
    toasts = page.locator("#toasts .toast")
    assert toasts.count() == 1
    main = page.locator("#main").bounding_box()
    assert main is not None
    charts = page.locator("canvas.chart")
    for where in ("section.job figure.fig8", "section.scene-panel"):  # a chart, then the 3D
        page.locator(where).scroll_into_view_if_needed()
        boxes = [charts.nth(i).bounding_box() for i in range(charts.count())]
        boxes.append(scene.bounding_box())
        for t in range(toasts.count()):
            toast = toasts.nth(t).bounding_box()
            assert toast is not None and toast["y"] >= 0 and toast["y"] + toast["height"] <= H
            for box in boxes:
                seen = intersection(box, main) if box else None  # its part on screen
                assert seen is None or intersection(seen, toast) is None, (where, box, toast)
    shown = toasts.count()
    toasts.last.click()  # a click dismisses one
    assert toasts.count() == shown - 1


def test_an_unknown_biopsy_says_so_without_loading(server: LiveServer, browser: Browser) -> None:
    page = browser.page
    page.goto(server.login_url("viewer"))
    page.get_by_role("heading", name="Recent jobs").wait_for()
    page.goto(f"{server.url}/#/biopsies/999999")
    viewer = page.locator("section.viewer")
    viewer.locator("p.error").filter(has_text=re.compile("999999")).wait_for()
    assert "Loading" not in viewer.inner_text()


@pytest.mark.slow
def test_the_embedded_3d_view_opens_with_visers_panel_minimised(
    tmp_path: Any,
) -> None:
    """viser's client below 576 px wide is its phone layout, its control panel a sheet open
    over the cloud; the console gives the 3D view more than that at 1366x768, so the
    panel opens minimised (the server minimises it) and the cloud is seen."""
    with live_server(tmp_path / "d") as server, chromium(width=W, height=H) as browser:
        page = browser.page
        page.goto(server.login_url("lims"))
        frame = page.locator("iframe.scene")
        frame.scroll_into_view_if_needed()
        box = frame.bounding_box()
        assert box is not None and box["width"] >= 600
        inner = page.frame_locator("iframe.scene")
        inner.get_by_text("octservo").first.wait_for(timeout=60_000)  # the panel's title bar
        page.wait_for_timeout(1000)
        assert not inner.get_by_text("Scene tree").is_visible()
