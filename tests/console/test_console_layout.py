"""The console fits a laptop's window once a job is shown (new-user audit, point 1): at
1280, 1366 and 1440 px wide nothing runs past the right edge, neither the page nor its
scrolling main area; TABLE II's headers wrap to fit.

The 3D view is off here (viser's software WebGL costs the loaded test machine seconds)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.console_testkit import LiveServer, chromium, converged_job, live_server

#: What overflows: the page, the main area (it scrolls by itself, so the page alone would
#: not show it), and the job panel's right edge against the window's.
MEASURE = """() => {
  const main = document.getElementById('main');
  const job = document.querySelector('section.job[data-job-id]').getBoundingClientRect();
  return {page: document.documentElement.scrollWidth, window: window.innerWidth,
          main: main.scrollWidth, mainBox: main.clientWidth, jobRight: job.right};
}"""


@pytest.fixture(scope="module")
def server_and_job(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[LiveServer, dict[str, Any]]]:
    with live_server(tmp_path_factory.mktemp("layout"), viser_port=None) as s:
        ids = prepare_reference(s, external_id="PAT-LAYOUT")
        job = converged_job(s, ids["biopsy"], NEAR_POSE)
        yield s, job


def assert_fits(page: Any, where: str) -> None:
    m = page.evaluate(MEASURE)
    assert m["page"] <= m["window"], (where, m)
    assert m["main"] <= m["mainBox"], (where, m)
    assert m["jobRight"] <= m["window"], (where, m)


@pytest.mark.parametrize("width", [1280, 1366, 1440])
def test_no_horizontal_overflow_with_a_job_shown(
    server_and_job: tuple[LiveServer, dict[str, Any]], width: int
) -> None:
    server, job = server_and_job
    with chromium(width=width, height=768) as b:
        page = b.page
        page.goto(server.login_url("operator"))
        panel = page.locator(f"section.job[data-job-id='{job['id']}']")
        panel.locator("summary").click()  # the criterion and TABLE II: behind Advanced
        panel.locator(".criterion").get_by_text("Measured:").wait_for()
        page.locator("canvas.chart[data-points]").first.wait_for(state="attached")
        assert_fits(page, f"console at {width}")
        # TABLE II's headers wrap: both tables fit their column, the θu z columns in sight.
        fits = "f => f.scrollWidth <= f.clientWidth"
        assert page.locator("figure.table2").evaluate(fits)
        box = page.locator("table.table2.errors thead th").last.bounding_box()
        assert box is not None and box["x"] + box["width"] <= width
        page.goto(f"{server.url}/#/monitor")
        page.locator(f"section.job[data-job-id='{job['id']}'] .criterion").get_by_text(
            "Measured:"
        ).wait_for()
        assert_fits(page, f"monitor at {width}")
