"""``octservo serve`` on its defaults (issue 9: scanner realism ``rig`` on by default in
``serve``, as in the demo and the benchmarks): ``Settings()``, the flags and the implicit rig
say ``rig``; the docs say what the code does; and a repositioning asked the way the console
asks it (its form's defaults, the fast strategy) converges at ``rig`` near the simulator's
truth. The other API suites pin ``ideal`` (``api_testkit.make_settings``, ``served``)."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from kits.api_testkit import (
    NEAR_POSE,
    follow_events,
    place,
    prepare_reference,
    register_and_acquire,
    running_app,
)
from kits.served import ROOT, served

from server.cli import _serve_settings, build_parser
from server.geometry.transforms import pose_error
from server.rigs import sim_rig_config
from server.services.settings import Settings


def test_settings_and_the_implicit_rig_default_to_rig() -> None:
    assert Settings().realism == "rig"
    sim = Settings().rig_config().scanner.sim
    assert sim is not None and sim.realism == "rig"
    assert sim_rig_config().scanner.sim.realism == "rig"  # type: ignore[union-attr]
    assert Settings(realism="ideal").rig_config().scanner.sim.realism == "ideal"  # type: ignore[union-attr]


def test_serve_without_flags_is_half_at_rig(tmp_path: Path) -> None:
    parser = build_parser()
    settings, why_not = _serve_settings(parser.parse_args(["serve", "--data-dir", str(tmp_path)]))
    assert why_not is None and settings is not None
    assert (settings.preset, settings.realism) == ("half", "rig")
    args = parser.parse_args(["serve", "--data-dir", str(tmp_path), "--realism", "ideal"])
    settings, _ = _serve_settings(args)
    assert settings is not None and settings.realism == "ideal"
    serve_help = parser._subparsers._group_actions[0].choices["serve"].format_help()  # type: ignore[union-attr]
    assert "default rig" in " ".join(serve_help.split())


def test_the_docs_say_serves_defaults() -> None:
    """The command-line synopsis's ``serve`` lines (docs/deployment.md) name the defaults the
    code has, and no sentence of the README or docs/ says ``serve`` starts at ``ideal``."""
    deployment = (ROOT / "docs" / "deployment.md").read_text()
    synopsis = deployment.split("    octservo serve ", 1)[1].split("    octservo token", 1)[0]
    said = dict(re.findall(r"\[--(preset|realism) [a-z|]+ \(default ([a-z]+)\)\]", synopsis))
    assert said == {"preset": Settings().preset, "realism": Settings().realism}, synopsis
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        words = " ".join(page.read_text().split())
        assert not re.search(r"`?serve`? (still )?starts at `?ideal", words), page.name


def _console_request(api_or_client: Any) -> dict[str, Any]:
    """The body the console's form sends untouched: only what differs from the API's
    defaults (web/js/actions.js ``requestBody``), so nothing; checked here to be the run the
    console offers, pca+icp with the fast strategy."""
    r = api_or_client.get("/openapi.json")
    assert r.status_code == 200, r.text
    props = r.json()["components"]["schemas"]["RepositionRequest"]["properties"]
    assert (props["method"]["default"], props["strategy"]["default"]) == ("pca+icp", "fast")
    return {}


def test_the_default_rig_repositions_as_the_console_asks(tmp_path: Path) -> None:
    """In-process, ``serve``'s settings (half grid, ``rig``; only the 3D view off): the
    console's request converges (or settles, within the bound it says) within 3x its
    tolerance of the truth. (Not the quarter grid:
    there the fast verdict's 0.05° is at ``rig``'s estimate noise, and about half the runs
    end "without 2 in a row".)"""
    settings = Settings(data_dir=tmp_path / "d", viser_port=None)
    with running_app(settings) as api:
        rig = api.ctx.rig
        assert rig.sim is not None and rig.sim.realism == rig.sim.scanner.realism == "rig"
        assert rig.preset.name == "half"
        ids = register_and_acquire(api)
        reference_truth = rig.sim.true_T_oct_sample()
        place(api, NEAR_POSE)
        body = _console_request(api)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202, r.text
        events = follow_events(api, r.json()["id"])
        end = events[-1]["data"]
        # converged, or settled at the estimate's floor with the 95 % bound it says it is
        # back within (about one run in several at the half grid: 2 scans in a row within
        # 0.05° is near its scatter there)
        assert end["state"] in ("converged", "settled"), events[-1]
        true_error = pose_error(reference_truth, rig.sim.true_T_oct_sample())
    t_um, r_deg = np.linalg.norm(true_error[:3]) * 1000, np.linalg.norm(true_error[3:])
    iterations = sum(e["event"] == "iteration" for e in events)
    print(f"half, rig, fast: {iterations} iterations, true error {t_um:.1f} µm {r_deg:.3f}°")
    assert t_um < 15.0 and r_deg < 0.15  # 3x the fast strategy's 5 µm, 0.05°
    if end["state"] == "settled":
        bound = end["bound"]["bound95"]
        assert t_um <= bound["t_um"] and r_deg <= bound["r_deg"], (t_um, r_deg, bound)


@pytest.mark.slow
def test_serve_on_its_defaults_repositions_as_the_console_asks(tmp_path: Path) -> None:
    """``python -m server.cli serve`` with no rig flag at all (half, ``rig``), over HTTP."""
    with served(tmp_path / "d", preset=None, realism=None) as server:
        with server.client("viewer") as c:
            assert c.get("/api/v1/devices").json()["grid"]["preset"] == "half"
        ids = prepare_reference(server)
        with server.client("lims") as c:
            near = {"translation_mm": list(NEAR_POSE[:3]), "rotation_deg": list(NEAR_POSE[3:])}
            with server.client("operator") as op:
                assert op.post("/api/v1/sim/placement", json=near).status_code == 200
            r = c.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json=_console_request(c))
            assert r.status_code == 202, r.text
            job_id, deadline = r.json()["id"], time.monotonic() + 180.0
            while (job := c.get(f"/api/v1/jobs/{job_id}").json())["state"] in (
                "queued",
                "running",
            ):
                assert time.monotonic() < deadline, job
                time.sleep(0.5)
        assert job["state"] == "converged", job
        assert "half" in job["reason"], job["reason"]  # verified on the reference's grid
    print(f"serve defaults: converged in {job['iteration']} iterations: {job['reason']}")
