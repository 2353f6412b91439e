"""The ``pca`` bound's allowance for what repeats from scan to scan (``settle.UNSEEN_BIAS``)
covers the paper's method's own error where no scatter shows it: the sample put back exactly
at its reference pose in a later session (``rig``, half preset), where the rim one session
sees and the other not moves the shared support's frame by about a lateral pitch (40 µm)
along the sample's long axis, the same at every scan of the job."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint
from server.servo.settle import UNSEEN_BIAS


@pytest.mark.parametrize("test", [1, 4])
def test_pca_at_the_reference_pose_is_within_its_unseen_bias(test: int) -> None:
    trial = next(t for t in load_trials() if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig", method="pca")
    rig, reference = setup.rig, setup.reference
    rig.place_sample_at_pose(trial.reference())
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    e = reference.estimator.estimate(
        rig.scanner.acquire(),
        platform_plane_hint=hint,
        previous_T_oct_sample=reference.T_oct_sample,
    )
    err = pose_error(e.T_oct_sample, reference.T_oct_sample)
    assert np.linalg.norm(err[:3]) <= UNSEEN_BIAS["pca"][0], err
