"""The demo's marked sites (issue 23, point 3): a trial file's ``site`` is validated; a trial
with one carries the site's TRE fields, and for an unchanged sample they are what the true
pose the loop ended at does to the site's material (checked by hand from that pose), with no
floor; the built-in set has the issue's samples and sites."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import Trial, load_trials, run_trial
from server.devices.sim.samples import procedural_sample
from server.devices.sim.site_truth import site_material
from server.geometry.transforms import apply_T

PAPER = {t.test: t for t in load_trials()}


def test_a_site_is_validated() -> None:
    base = PAPER[4].model_dump()
    with pytest.raises(ValueError, match="radius_mm"):
        Trial.model_validate(base | {"site": {"center_mm": [5.0, 3.8], "radius_mm": 9.0}})
    with pytest.raises(ValueError, match="depth"):
        Trial.model_validate(
            base | {"site": {"center_mm": [5.0, 3.8], "radius_mm": 0.5, "depth": 1}}
        )


def test_the_builtin_set_is_the_issues() -> None:
    trials = load_trials(builtin="sites")
    assert len(trials) >= 8
    assert {t.sample for t in trials} == {"fly", "branch"}
    kinds = {next(iter(c.model_dump(exclude_none=True))) for t in trials for c in t.change or []}
    assert {"deform", "shrink", "cut"} <= kinds
    radii = [t.site.radius_mm for t in trials if t.site is not None]
    assert len(radii) == len(trials) and min(radii) == 0.25 and max(radii) == 0.75


def test_a_trials_site_tre_is_the_true_poses(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.bench import demo

    ends = []
    real = demo._trial_result

    def keep(trial, setup, result, **kw):  # type: ignore[no-untyped-def]
        ends.append((setup.T_ref_true.copy(), setup.rig.true_T_oct_sample().copy()))
        return real(trial, setup, result, **kw)

    monkeypatch.setattr(demo, "_trial_result", keep)
    site = {"center_mm": [5.1, 3.85], "radius_mm": 0.4}
    trial = Trial.model_validate(PAPER[4].model_dump() | {"site": site})  # the fly, unchanged
    r = run_trial(trial, method="pca+icp", preset="quarter", strategy="fast").to_json()
    assert r["state"] == "converged", r["reason"]
    T_ref, T_end = ends[-1]
    # By hand: the site's material is rigid, so each point moved by T_end · T_ref⁻¹.
    material = site_material(procedural_sample("fly"), T_ref, center_mm=(5.1, 3.85), radius_mm=0.4)
    P = material.points_ref_mm
    e_um = 1000 * (apply_T(T_end @ np.linalg.inv(T_ref), P) - P)
    assert r["site_n_points"] == len(P) > 500
    assert r["site_tre_rms_um"] == pytest.approx(np.sqrt((e_um**2).sum(1).mean()), rel=1e-6)
    assert r["site_tre_depth_um"] == pytest.approx(np.sqrt((e_um[:, 2] ** 2).mean()), rel=1e-6)
    assert r["site_tre_p95_um"] == pytest.approx(np.percentile(np.linalg.norm(e_um, axis=1), 95))
    assert r["site_tre_floor_um"] < 1e-3  # a rigid motion: nothing left after its own fit
    assert r["site_weighted"] is True and r["site_tre_estimate_um"] > 0.0
    assert r["site_tre_rms_um"] < 10.0 and r["site_within_floor"] is (
        r["site_tre_rms_um"] <= r["site_tre_floor_um"] + 5.0
    )
