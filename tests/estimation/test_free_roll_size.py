"""A shape with a free roll is sized as a whole, never per axis (issue 24: the standing cores'
determined DoF scattered 0.1-0.35° from scan to scan). The estimate holds the roll the shape
does not tell at the reference's, so a put-back rolled about the core's axis is registered with
the core's small asymmetries (its 15 µm bow, its taper) turned away from where the reference had
them. The per-axis size fit read that difference as a strain (the thickness +4-11 % on an
unchanged core), and since the sample frame's e3 lies ~13° off the core's own axis, the
strain tilted the top disk the pose is read from."""

from __future__ import annotations

import numpy as np
import pytest
from kits.put_back import loop_estimates

from server.bench.demo import TrialRig, trial_rig
from server.bench.trials import Trial
from server.geometry.transforms import FloatArray, invert_T, pose_error, rotation_from_theta_u


@pytest.fixture(scope="module")
def standing_core() -> TrialRig:
    """The standing-core subset's trial 11 (``random_putback_trials(11, seed=1,
    shapes=["standing-core"])[10]``, its poses written out): the core stands ~15° off the beam
    at its reference, the roll about its axis free (its information ratio 0.0042)."""
    trial = Trial(
        test=11,
        sample="standing-core",
        lambda_t=3.0,
        lambda_r=0.52,
        reference_pose=(3.4265, 3.8178, 1.1175, 7.2793, 1.1455, 8.6746),
        initial_pose=(6.117, 3.314, 1.409, 9.1342, 1.8515, -3.6729),
    )
    return trial_rig(trial, method="pca+icp", preset="half", realism="rig")


def _truth_now(setup: TrialRig) -> FloatArray:
    """The sample's true pose now in the reference's measured convention (its PCA frame)."""
    X = invert_T(setup.T_ref_true) @ setup.reference.T_oct_sample
    return setup.rig.true_T_oct_sample() @ X


def test_a_rolled_unchanged_core_reads_its_tilt_and_no_strain(standing_core: TrialRig) -> None:
    """The core at its reference pose but turned 20° about the beam (its roll, which the
    shape leaves free, and the tilt's direction with it), unchanged: each of 5 half scans,
    estimated as the loop does (from the last estimate), is within 0.06° of the truth on the
    DoF the shape determines, and reports no size per axis. On the code before, every one of
    them was 0.11-0.14° off (0.15-0.35° on other scans of it), with a thickness read at +4-11 %."""
    setup = standing_core
    rig, estimator = setup.rig, setup.reference.estimator
    obs = estimator.observability()
    assert obs is not None and any(dof.rotation for dof in obs.free)
    assert estimator.reference is not None and not estimator.reference.size_per_axis
    T = setup.T_ref_true.copy()
    T[:3, :3] = rotation_from_theta_u(np.deg2rad([0.0, 0.0, -20.0])) @ T[:3, :3]
    rig.place_sample(T_oct_sample=T)
    T_ref = setup.reference.T_oct_sample
    truth, parts = obs.split(pose_error(T_ref, _truth_now(setup)))
    assert abs(parts[0]) > 15.0  # rolled well away from the reference's
    errors, axes = [], []
    # The first estimate has no previous one (the loop's look): judged from the second on.
    for est in loop_estimates(setup, scans=6)[1:]:
        determined, _ = obs.split(pose_error(T_ref, est.T_oct_sample))
        errors.append(float(np.linalg.norm(determined[3:] - truth[3:])))
        axes.append(est.quality.scale_change_axes_pct)
    assert max(errors) < 0.06, errors
    assert axes == [None] * len(axes), axes
