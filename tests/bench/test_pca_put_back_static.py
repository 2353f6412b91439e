"""The paper's method (``pca``) at ``rig`` realism, the sample put back exactly at its
reference pose in a later session (issue 23's paper Show): the session's levels let it see
more or less of the sample's rim than the reference did, and the degraded fly lost material,
which moved the full cloud's PCA frame 0.69° (branch, trial 1) and 8.4° / 105 µm (degraded
fly, trial 10) off the reference's; the frames of the part both clouds share
(``pca_support``) read 0.39° and 1.0° / 15 µm (half preset)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint
from server.servo.trace_bound import UNSEEN_BIAS


def _error_at_reference(test: int) -> np.ndarray:
    """``pca``'s pose error (mm, deg) with trial ``test``'s sample back exactly at its
    reference pose in a later session (``rig``, half preset)."""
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
    return pose_error(e.T_oct_sample, reference.T_oct_sample)


@pytest.mark.parametrize(("test", "max_deg", "max_um"), [(1, 0.5, 45.0), (10, 3.0, 50.0)])
def test_pca_at_the_reference_pose_reads_the_reference(
    test: int, max_deg: float, max_um: float
) -> None:
    err = _error_at_reference(test)
    assert np.linalg.norm(err[3:]) < max_deg, err
    assert 1000.0 * np.linalg.norm(err[:3]) < max_um, err


@pytest.mark.parametrize("test", [1, 4])
def test_pca_at_the_reference_pose_is_within_its_unseen_bias(test: int) -> None:
    """The ``pca`` bound's allowance for what repeats from scan to scan
    (``trace_bound.UNSEEN_BIAS``) covers the paper's method's own error where no scatter shows it:
    the rim one session sees and the other not moves the shared support's frame by about a
    lateral pitch (40 µm) along the sample's long axis, the same at every scan of the job."""
    err = _error_at_reference(test)
    assert np.linalg.norm(err[:3]) <= UNSEEN_BIAS["pca"][0], err
