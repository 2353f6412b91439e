"""Screenshots of the console for docs/ at 1366x768 and 1920x1080 (issue 12): the console
with a reference chosen and a job's verdict with its criterion, the fault banner after an
emergency stop, a job failed at the workspace offering to home the robot, the confirmation
before a move, the monitoring page and the biopsy viewer.

Run from the repository root (Debian's chromium and the playwright package are needed):

    python scripts/console_screenshots.py [--out docs]

It serves the app on a free loopback port over a throw-away data directory (simulator,
quarter preset, the 3D view on), drives the rig through the API, and has headless Chromium
take each page at the window's size (what is visible without scrolling)."""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from api_testkit import NEAR_POSE, REFERENCE_POSE  # noqa: E402
from console_testkit import LiveServer, chromium, live_server  # noqa: E402

SIZES = ((1366, 768), (1920, 1080))


def _wait_job(server: LiveServer, job_id: int) -> dict[str, Any]:
    import time

    with server.client("viewer") as c:
        for _ in range(600):
            job = c.get(f"/api/v1/jobs/{job_id}").json()
            if job["state"] not in ("queued", "running"):
                return job  # type: ignore[no-any-return]
            time.sleep(0.1)
    raise RuntimeError(f"job {job_id} did not end")


def prepare(server: LiveServer) -> dict[str, int]:
    """A patient, a sample, a reference, a converged job, and a job failed at the W limit."""
    with server.client("operator") as c:
        p = c.post("/api/v1/patients", json={"external_id": "PAT-2024-0173"}).json()
        c.post("/api/v1/patients", json={"external_id": "PAT-2024-0174"})
        s = c.post(
            f"/api/v1/patients/{p['id']}/samples", json={"label": "left wing", "kind": "insect"}
        ).json()
        place = {"translation_mm": REFERENCE_POSE[:3], "rotation_deg": REFERENCE_POSE[3:]}
        c.post("/api/v1/sim/placement", json=place)
        ref = c.post(f"/api/v1/samples/{s['id']}/biopsies").json()
        near = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        c.post("/api/v1/sim/placement", json=near)
        ok = _wait_job(server, c.post(f"/api/v1/biopsies/{ref['id']}/reposition").json()["id"])
        # The robot left at its W limit: the next repositioning that needs more W fails.
        server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 30.0])
        far = {"translation_mm": NEAR_POSE[:3], "rotation_deg": [*NEAR_POSE[3:5], NEAR_POSE[5] + 4]}
        c.post("/api/v1/sim/placement", json=far)
        bad = _wait_job(server, c.post(f"/api/v1/biopsies/{ref['id']}/reposition").json()["id"])
    return {
        "patient": p["id"],
        "sample": s["id"],
        "reference": ref["id"],
        "converged": ok["id"],
        "failed": bad["id"],
        "followup": ok["followup_biopsy_id"],
    }


def choose(page: Any, ids: dict[str, int]) -> None:
    page.get_by_role("button", name="PAT-2024-0173").click()
    page.get_by_role("heading", name="Samples of PAT-2024-0173").wait_for()
    page.get_by_role("button", name="left wing (insect)").click()
    page.get_by_label(f"reference {ids['reference']}").check()


def shoot(page: Any, out: Path, name: str, w: int, h: int) -> None:
    page.wait_for_timeout(2500)  # the 3D view (software WebGL here) and the images settle
    path = out / f"console_{name}_{w}x{h}.png"
    page.screenshot(path=str(path))
    print("wrote", path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def pages(server: LiveServer, ids: dict[str, int], out: Path) -> Iterator[None]:
    for w, h in SIZES:
        with chromium(width=w, height=h) as b:
            page = b.page
            page.goto(server.login_url("operator"))
            page.get_by_role("heading", name="Patients, samples, biopsies").wait_for()
            page.locator("[data-banner=warn]").wait_for()
            choose(page, ids)
            page.wait_for_selector(".job-remedy .remedy")
            shoot(page, out, "workspace-failure", w, h)
            page.goto(f"{server.url}/#/jobs/{ids['converged']}")
            page.wait_for_selector("section.job[data-state=converged] .criterion strong")
            shoot(page, out, "verdict", w, h)
            page.goto(f"{server.url}/#/")
            page.get_by_role("button", name="Home the robot").first.click()
            page.wait_for_selector("dialog.confirm[open]")
            shoot(page, out, "confirm-home", w, h)
            page.get_by_role("button", name="Cancel").click()
            page.locator("#estop").click()
            page.wait_for_selector("[data-banner=fault]")
            shoot(page, out, "fault-banner", w, h)
            page.goto(f"{server.url}/#/monitor")
            page.get_by_role("heading", name="Recent jobs").wait_for()
            shoot(page, out, "monitor", w, h)
            page.locator(".banner-clear").click()
            page.get_by_role("button", name="Clear the fault").click()  # it asks first
            page.wait_for_selector(".banner[data-state=warn]")
            page.goto(f"{server.url}/#/biopsies/{ids['followup']}")
            page.locator("img.slice-img[data-loaded]").first.wait_for()
            shoot(page, out, "viewer", w, h)
            yield


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, live_server(Path(tmp) / "d") as server:
        ids = prepare(server)
        for _ in pages(server, ids, args.out):
            pass


if __name__ == "__main__":
    main()
