"""The ant under the default in-scan vibration (issues 21, 24, 27; ``motion_fit``): still
scans at the artefacts set's test 14 reference pose, its reference and each scan shaken by
0.3 µm rms at 10 Hz (``motion.py``'s default; the trial's own 1 µm would be harsher)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.devices.presets import PRESETS
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint


@pytest.mark.slow  # ~20-30 s of full scans
@pytest.mark.xfail(
    strict=True,
    reason="open (issues 21/24/27): the per-B-scan correction that fixes it (motion_fit under "
    "1 µm, every round) gave a FALSE converged verdict on the artefacts set's test 7",
)
def test_a_still_ant_under_the_default_vibration_reads_its_reference_pose() -> None:
    """Full scans' B-scans see a cycle of the vibration every 0.38 mm, under the ant's 0.8 mm
    width: its roll about its long axis, weakly held by its rounded back, slid 0.11-0.12° in
    half the scans (3-4x what a rigid fit of the true offsets gives) while the readings
    (0.17-0.5 µm rms) stayed under the correction's threshold (main: 0.131, 0.008, 0.017,
    0.119°). Taken off against the reference under 1 µm too, every round: 0.004-0.024°."""
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == 14)
    assert trial.artefacts is not None and trial.artefacts.motion is not None
    motion = trial.artefacts.motion.model_copy(update={"vibration_um": 0.3})
    trial = trial.model_copy(
        update={"artefacts": trial.artefacts.model_copy(update={"motion": motion})}
    )
    setup = trial_rig(trial, preset="full", realism="rig")
    rig, estimator = setup.rig, setup.reference.estimator
    rig.place_sample_at_pose(list(trial.reference()))
    off_deg = []
    for _ in range(4):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(
            rig.scanner.acquire_pattern(PRESETS["full"]), platform_plane_hint=hint
        )
        assert est.quality.matched, est.quality
        err = pose_error(est.T_oct_sample, setup.reference.T_oct_sample)
        off_deg.append(float(np.linalg.norm(err[3:])))
    assert max(off_deg) < 0.06, off_deg
