"""The paper's method (``pca``) at ``rig`` realism, the sample put back exactly at its
reference pose in a later session (issue 23's paper Show): the session's levels let it see
more or less of the sample's rim than the reference did, which moved the full cloud's PCA
frame 0.69° (branch, trial 1) and 0.36° (ant, trial 9); the frames of the part both clouds
share (``pca_support``) put it back within 0.11° and 0.10° (half preset)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint


@pytest.mark.parametrize("test", [1, 9])
def test_pca_at_the_reference_pose_reads_the_reference(test: int) -> None:
    trial = next(t for t in load_trials() if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig", method="pca")
    rig, reference = setup.rig, setup.reference
    rig.place_sample_at_pose(trial.reference())  # back where the reference was taken
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    e = reference.estimator.estimate(
        rig.scanner.acquire(),
        platform_plane_hint=hint,
        previous_T_oct_sample=reference.T_oct_sample,
    )
    err = pose_error(e.T_oct_sample, reference.T_oct_sample)
    assert np.linalg.norm(err[3:]) < 0.25, err  # the paper's own figure: 0.41 ± 0.16°
    assert 1000.0 * np.linalg.norm(err[:3]) < 45.0, err
