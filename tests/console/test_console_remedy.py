"""A failed servo job's "What to do" fits its verdict and its own settings (new-user audit,
points 3 and 4): a fast job that diverged gets advice and its buttons; a pca+icp job that
oscillated or stalled is not told to use PCA + ICP, and "lower gains" comes with a button
that retries with half the gains (shown in the confirmation, sent as shown).

A real failed job's page, its row answered with the verdict under test: the servo loop's
own words (``ServoLoop`` ends a job with its tracker's ``why`` and ``remedy()``), since a
real divergence or oscillation is hard to make on the simulator at will."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import Browser, LiveServer, chromium, live_server, run_job

from server.servo.convergence import remedy

DIVERGING_FAST = (
    "the error grew 4 scans in a row on the quarter pattern (81.2 µm, 0.912° now); "
    + remedy("diverging", method="pca+icp")
)
OSCILLATING = (
    "the error oscillates: θu_z changed sign 8 times in 10 iterations (0.31, -0.29, 0.3 °) "
    "without shrinking by half; "
)
STALLED = (
    "the translation error stopped decreasing at 9.1 µm (tolerance 2 µm; over 12 iterations "
    "the gains promise a factor 0.01, it was 0.98); "
)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("remedy"), viser_port=None) as s:
        yield s


@pytest.fixture(scope="module")
def failed(server: LiveServer) -> dict[str, Any]:
    ids = prepare_reference(server, external_id="PAT-REMEDY")
    job = run_job(server, ids["biopsy"], NEAR_POSE, max_iterations=2, method="pca")
    assert job["state"] == "failed", job
    return job


@pytest.fixture
def browser() -> Iterator[Browser]:
    with chromium(width=1366, height=768) as b:
        yield b


def show_as(page: Any, server: LiveServer, job: dict[str, Any], reason: str, **params: Any) -> Any:
    """The job's page, its row saying it failed with ``reason`` under ``params``."""
    row = job | {"state": "failed", "reason": reason, "params": job["params"] | params}
    page.unroute(f"**/api/v1/jobs/{job['id']}")
    page.route(
        f"**/api/v1/jobs/{job['id']}",
        lambda r: r.fulfill(content_type="application/json", body=json.dumps(row)),
    )
    page.goto(f"{server.url}/#/jobs/{job['id']}")
    page.reload()  # a new route's page, whatever the hash was
    box = page.locator(".job-remedy .remedy")
    box.wait_for()
    return box


def test_a_fast_job_that_diverged_says_what_to_do(
    server: LiveServer, failed: dict[str, Any], browser: Browser
) -> None:
    page = browser.page
    page.goto(server.login_url("lims"))
    box = show_as(page, server, failed, DIVERGING_FAST, strategy="fast", method="pca+icp")
    assert box.get_attribute("data-verdict") == "diverging"
    words = box.inner_text()
    assert "What to do: Check the hand-eye calibration" in words and "lower gains" in words
    assert "PCA + ICP" not in words
    assert box.get_by_role("button", name="Try again with the same settings").is_visible()
    assert box.get_by_role("button", name="Try again with lower gains").is_visible()


def test_pca_icp_advice_fits_the_job_and_lower_gains_has_its_button(
    server: LiveServer, failed: dict[str, Any], browser: Browser
) -> None:
    page = browser.page
    page.goto(server.login_url("lims"))
    paper = {"strategy": "paper", "method": "pca+icp", "lambda_t": 3.0, "lambda_r": 0.52}
    box = show_as(
        page, server, failed, OSCILLATING + remedy("oscillating", method="pca+icp"), **paper
    )
    assert box.get_attribute("data-verdict") == "oscillating"
    words = box.inner_text()
    assert "lower gains" in words and "PCA + ICP" not in words
    # Lower gains: half λt and λr at the job's control step (its default 1/max λ, kept).
    sent: list[dict[str, Any]] = []
    page.route(
        f"**/api/v1/biopsies/{failed['biopsy_id']}/reposition",
        lambda r: (sent.append(r.request.post_data_json), r.abort()),
    )
    box.get_by_role("button", name="Try again with lower gains").click()
    dialog = page.locator("dialog.confirm[open]")
    said = dialog.inner_text()
    assert "3 1/s → 1.5 1/s" in said and "0.52 1/s → 0.26 1/s" in said
    assert "0.333 s, as before" in said
    dialog.get_by_role("button", name="Reposition again").click()
    page.wait_for_function("() => !document.querySelector('dialog.confirm[open]')")
    page.wait_for_timeout(300)
    assert len(sent) == 1, sent
    body = sent[0]
    assert body["lambda_t"] == pytest.approx(1.5) and body["lambda_r"] == pytest.approx(0.26)
    assert body["control_step_s"] == pytest.approx(1 / 3)
    assert body["method"] == "pca+icp" and body["strategy"] == "paper"

    # Stalled: a larger tolerance, not PCA + ICP, and a button for it (twice the job's).
    box = show_as(page, server, failed, STALLED + remedy("stalled", method="pca+icp"), **paper)
    assert box.get_attribute("data-verdict") == "stalled"
    words = box.inner_text()
    assert "larger tolerance" in words and "PCA + ICP" not in words
    box.get_by_role("button", name="Try again with a larger tolerance").click()
    dialog = page.locator("dialog.confirm[open]")
    t, r = failed["params"]["tol_t_mm"], failed["params"]["tol_r_deg"]
    assert f"{1000 * t:.1f} µm, {r:.3f}° → {2000 * t:.1f} µm, {2 * r:.3f}°" in dialog.inner_text()
    dialog.get_by_role("button", name="Cancel").click()

    # A PCA job is told about PCA + ICP.
    box = show_as(
        page, server, failed, OSCILLATING + remedy("oscillating", method="pca"), method="pca"
    )
    assert "or method PCA + ICP" in box.inner_text()


def test_a_fast_jobs_criterion_is_worded_with_its_own_settings(
    server: LiveServer, failed: dict[str, Any], browser: Browser
) -> None:
    """The job's ``params`` leave the fast strategy's tuning to GET /jobs/{id}/settings; the
    criterion beside the verdict is worded from there (3 scans asked here, not the default
    2), not from defaults the page would assume."""
    page = browser.page
    page.goto(server.login_url("lims"))
    settings = {"job_id": failed["id"], "settings": {"fast": {"n_verify": 3, "regions": False}}}
    page.route(
        f"**/api/v1/jobs/{failed['id']}/settings",
        lambda r: r.fulfill(content_type="application/json", body=json.dumps(settings)),
    )
    show_as(
        page,
        server,
        failed,
        DIVERGING_FAST,
        strategy="fast",
        method="pca+icp",
        tol_t_mm=0.005,
        tol_r_deg=0.05,
    )
    criterion = page.locator("section.job .criterion")
    criterion.get_by_text("3 consecutive scans").wait_for()
    assert "on a window of it" not in criterion.inner_text()  # regions off: no windows
