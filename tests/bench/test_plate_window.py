"""The ant's last scans (issues 21, 27): windows about the sample that take a strip of the
platform's plate into every B-scan, so the table's axial motion is read off it and taken off
(``estimation.plate_motion``), at the pose a put-back ends in: paper test 8's ant held at its
reference pose by a platform tilted 13°, which leaves the plate out of the depth range on
one side of it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import server.estimation.pipeline as pipeline
from server.bench.demo import TrialRig, load_trials, trial_rig
from server.devices.presets import PRESETS
from server.estimation.plate_motion import PlateMotion
from server.geometry.transforms import invert_T, pose_error, theta_u
from server.servo.loop import platform_plane_hint
from server.servo.strategy import FastPlan

pytestmark = pytest.mark.slow  # a full reference and a few windows: ~40 s

FULL = PRESETS["full"]


def _held_at_reference(setup: TrialRig) -> float:
    """The platform moved (from the truth: a test's shortcut for the servo's run) so that the
    put-back sample lies at its reference pose again; how far it turned (deg)."""
    rig = setup.rig
    T_ob = rig.T_oct_base_true
    T_bp = rig.hexapod.true_T_base_platform()
    fix = invert_T(T_ob) @ setup.T_ref_true @ invert_T(rig.true_T_oct_sample()) @ T_ob
    T_target = fix @ T_bp
    pivot = rig.hexapod.pivot_mm
    p0, p1 = (T @ np.append(pivot, 1.0) for T in (T_bp, T_target))
    rotation = np.rad2deg(theta_u(T_target[:3, :3] @ T_bp[:3, :3].T))
    rig.hexapod.move_relative(translation_mm=(p1 - p0)[:3], rotation_deg=rotation)
    return float(np.linalg.norm(rotation))


def test_the_ants_windows_read_the_plate_and_hold_its_roll(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Before: the window 0.4 mm about the cloud held ≥ 8 plate A-scans in 65 % of its
    B-scans, so no motion was taken off and the roll scattered by 0.057° (std of 8); the
    last scans' ±0.1° about x, the verdict's `settled` ±0.20°. After: every window read
    (≥ 80 % of its B-scans), the roll's error within 0.016° std."""
    trial = next(t for t in load_trials(builtin="paper") if t.test == 8)
    setup = trial_rig(trial, preset="full", realism="rig", method="pca+icp")
    assert _held_at_reference(setup) > 10.0  # the platform tilted to hold the put-back
    rig, estimator = setup.rig, setup.reference.estimator
    true = pose_error(setup.T_ref_true, rig.true_T_oct_sample())
    assert np.linalg.norm(true[3:]) < 0.01 and np.linalg.norm(true[:3]) < 0.002, true
    plan = FastPlan(
        patterns=(FULL,), reference_pattern=FULL, tol_t_mm=0.005, tol_r_deg=0.05, regions=True
    )
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    full = estimator.estimate(rig.scanner.acquire_pattern(FULL), platform_plane_hint=hint)
    plan.see(full.points_mm)  # where the servo's next window goes
    window = plan.window
    assert window is not None
    read: list[PlateMotion | None] = []
    original = pipeline.read_plate_motion

    def spy(*args: Any, **kwargs: Any) -> PlateMotion | None:
        read.append(original(*args, **kwargs))
        return read[-1]

    monkeypatch.setattr(pipeline, "read_plate_motion", spy)
    rolls: list[float] = []
    for _ in range(5):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(rig.scanner.acquire_pattern(window), platform_plane_hint=hint)
        assert est.quality.matched, est.quality
        rolls.append(float(pose_error(setup.reference.T_oct_sample, est.T_oct_sample)[3] - true[3]))
    assert all(m is not None and m.covered >= 0.8 for m in read), read
    assert float(np.sqrt(np.mean(np.square(rolls)))) < 0.035, rolls
