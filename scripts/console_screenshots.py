"""Screenshots of the console for docs/ at 1366x768 and 1920x1080 (issues 12 and 26): the
main flow's three steps with a converged result, the same with the Advanced settings open, a
repositioning running (its status, rig time and time left), a field refused in the form's
words, a job's verdict with its criterion, the fault banner after an emergency stop, a job
failed at the workspace offering to home the robot, the confirmation before a move, the
monitoring page, the calibration page and the biopsy viewer.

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

from kits.api_testkit import NEAR_POSE, REFERENCE_POSE  # noqa: E402
from kits.console_testkit import LiveServer, chromium, live_server  # noqa: E402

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
    bad = _fail(server, ref["id"])
    return {
        "patient": p["id"],
        "sample": s["id"],
        "reference": ref["id"],
        "converged": ok["id"],
        "failed": bad["id"],
        "followup": ok["followup_biopsy_id"],
    }


def _fail(server: LiveServer, reference: int) -> dict[str, Any]:
    """The robot left at its W limit: the next repositioning that needs more W fails."""
    server.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 30.0])
    with server.client("operator") as c:
        far = {"translation_mm": NEAR_POSE[:3], "rotation_deg": [*NEAR_POSE[3:5], NEAR_POSE[5] + 4]}
        c.post("/api/v1/sim/placement", json=far)
        return _wait_job(server, c.post(f"/api/v1/biopsies/{reference}/reposition").json()["id"])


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


def _converge(server: LiveServer, reference: int) -> dict[str, Any]:
    """The robot home, the sample put back near the reference, a repositioning to it."""
    with server.client("operator") as c:
        c.post("/api/v1/robot/home")
        near = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        c.post("/api/v1/sim/placement", json=near)
        return _wait_job(server, c.post(f"/api/v1/biopsies/{reference}/reposition").json()["id"])


def _slow(server: LiveServer, reference: int) -> int:
    """A repositioning slow enough to be seen running (the paper's strategy, a short Δt)."""
    with server.client("operator") as c:
        c.post("/api/v1/robot/home")
        near = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        c.post("/api/v1/sim/placement", json=near)
        body = {"strategy": "paper", "control_step_s": 0.05, "max_iterations": 1000}
        return int(c.post(f"/api/v1/biopsies/{reference}/reposition", json=body).json()["id"])


def flow(page: Any, server: LiveServer, ids: dict[str, int], out: Path, w: int, h: int) -> None:
    """The main flow: converged, Advanced open, running, a refused field."""
    _converge(server, ids["reference"])
    page.goto(f"{server.url}/#/")
    page.wait_for_selector("section.actions[data-ready='1']")
    page.wait_for_selector(".step-3 .big-status[data-state=converged]")
    page.evaluate("() => document.querySelectorAll('.flow > .step').forEach(s => s.scrollTop = 0)")
    shoot(page, out, "flow", w, h)
    page.get_by_text("Advanced: pose method, strategy, gains").click()
    shoot(page, out, "advanced", w, h)
    page.locator("input[name=lambda_t]").fill("1000")
    page.locator("section.actions").get_by_role("button", name="Reposition", exact=True).click()
    page.get_by_text("Not sent:").wait_for()
    shoot(page, out, "refused", w, h)
    page.locator("input[name=lambda_t]").fill("3")
    page.get_by_text("Advanced: pose method, strategy, gains").click()  # closed again
    job = _slow(server, ids["reference"])
    page.wait_for_function(
        "() => /left$/.test(document.querySelector('.step-3 .status-time')?.textContent ?? '')",
        timeout=90_000,
    )
    shoot(page, out, "running", w, h)
    with server.client("operator") as c:
        c.post(f"/api/v1/jobs/{job}/stop")
    _wait_job(server, job)


def calibration(page: Any, server: LiveServer, out: Path, w: int, h: int) -> None:
    """The calibration page after a short run (3 motions), its result not applied."""
    page.goto(f"{server.url}/#/calibration")
    page.locator("input[name=n_motions]").fill("3")
    page.get_by_role("button", name="Run the calibration").click()
    page.locator("dialog.confirm[open]").get_by_role("button", name="Run the calibration").click()
    page.wait_for_selector(
        "section.calibration[data-state=succeeded], section.calibration[data-state=failed]",
        timeout=180_000,
    )
    shoot(page, out, "calibration", w, h)


def pages(server: LiveServer, ids: dict[str, int], out: Path) -> Iterator[None]:
    for i, (w, h) in enumerate(SIZES):
        if i:  # the failed job the latest again, the robot at its limit
            ids["failed"] = _fail(server, ids["reference"])["id"]
        with chromium(width=w, height=h) as b:
            page = b.page
            page.goto(server.login_url("admin"))
            page.get_by_role("heading", name="Patients, samples, biopsies").wait_for()
            page.locator("[data-banner=warn]").wait_for()
            choose(page, ids)
            page.wait_for_selector(".job-remedy .remedy")
            page.locator(".job-remedy .remedy").scroll_into_view_if_needed()
            shoot(page, out, "workspace-failure", w, h)
            flow(page, server, ids, out, w, h)
            calibration(page, server, out, w, h)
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
            page.wait_for_selector(".banner:not([data-state=fault])", state="attached")
            page.goto(f"{server.url}/#/biopsies/{ids['followup']}")
            page.locator("img.slice-img[data-loaded]").first.wait_for()
            shoot(page, out, "viewer", w, h)
            yield


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument(
        "--no-3d",
        action="store_true",
        help="serve without the viser scene (its software WebGL can starve a loaded machine's "
        "headless page; the three steps are above it anyway)",
    )
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    extra = {"viser_port": None} if args.no_3d else {}
    with tempfile.TemporaryDirectory() as tmp, live_server(Path(tmp) / "d", **extra) as server:
        ids = prepare(server)
        for _ in pages(server, ids, args.out):
            pass


if __name__ == "__main__":
    main()
