"""The ant's weakly held roll under the simulator's default table vibration (0.3 µm rms at
10 Hz; issues 21, 24), with the motion read off the platform's plate and taken off the
reference and every scan (``estimation/plate_motion``): still full scans at the artefacts
set's reference pose (tests 2 and 14, the ant)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.devices.presets import PRESETS
from server.devices.sim.artefacts import Motion
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint

pytestmark = pytest.mark.slow  # ~25-50 s of full scans


def _still_rolls_deg(test: int, *, vibration_um: float, scans: int) -> list[float]:
    """Each still full scan's rotation off the reference pose (deg): the reference under the
    reference session's default vibration, the scans under ``vibration_um``."""
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == test)
    assert trial.artefacts is not None
    motion = (trial.artefacts.motion or Motion()).model_copy(update={"vibration_um": vibration_um})
    trial = trial.model_copy(
        update={"artefacts": trial.artefacts.model_copy(update={"motion": motion})}
    )
    setup = trial_rig(trial, preset="full", realism="rig")
    rig, estimator = setup.rig, setup.reference.estimator
    rig.place_sample_at_pose(list(trial.reference()))
    off = []
    for _ in range(scans):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(
            rig.scanner.acquire_pattern(PRESETS["full"]), platform_plane_hint=hint
        )
        assert est.quality.matched, est.quality
        err = pose_error(est.T_oct_sample, setup.reference.T_oct_sample)
        off.append(float(np.linalg.norm(err[3:])))
    return off


def test_a_shaken_reference_no_longer_biases_a_still_put_back() -> None:
    """Test 14's reference (its plate seen) shaken by the default 0.3 µm, the put-back still
    under a liquid that hides the plate: every scan read the reference's shake, -0.049 to
    -0.063° about x (six scans); with the reference corrected, 0.002-0.022°."""
    off = _still_rolls_deg(14, vibration_um=0.0, scans=3)
    assert max(off) < 0.035, off


def test_a_still_ant_whose_plate_is_seen_reads_its_reference_pose() -> None:
    """Test 2's pose (the plate seen by every B-scan), the reference and each scan shaken by
    0.3 µm: -0.045 to -0.004° about x before (six scans), -0.005 to 0.013° with the motion
    read off the plate."""
    off = _still_rolls_deg(2, vibration_um=0.3, scans=4)
    assert max(off) < 0.025, off
