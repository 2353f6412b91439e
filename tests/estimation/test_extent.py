"""A side seen further down than the reference saw it (issue 24's domain run): a steep side's
grazing return clears the threshold or not as the session's level decides, and the points
beyond the reference's extent neither pull the pose nor count against the match check."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import TrialRig, trial_rig
from server.bench.putbacks import random_putback_trials
from server.estimation.extent import MAX_SHARE, beyond_extent
from server.geometry.transforms import FloatArray, invert_T, pose_error
from server.servo.observe import acquire


def _truth_now(setup: TrialRig) -> FloatArray:
    """The sample's true pose now in the reference's measured convention (its PCA frame)."""
    X = invert_T(setup.T_ref_true) @ setup.reference.T_oct_sample
    return setup.rig.true_T_oct_sample() @ X


@pytest.fixture(scope="module")
def lying_core() -> TrialRig:
    """The domain run's (seed 1) trial 7, a lying core, put back at its reference pose in
    the next session, where it shows its sides down to ~0.75 mm below its top, the
    reference to ~0.33 mm: ~12 % of its cloud lies beyond the reference's extent."""
    trial = random_putback_trials(7, seed=1)[6]
    assert trial.sample == "core"
    trial = trial.model_copy(update={"initial_pose": trial.reference_pose})
    return trial_rig(trial, method="pca+icp", preset="half", realism="rig")


def test_points_beyond_the_references_extent_neither_pull_the_pose_nor_fail_the_match(
    lying_core: TrialRig,
) -> None:
    """Later estimates (a previous one given, as in the loop) of the core back at its
    reference: on the code before, its cloud's 12 % beyond the reference pulled the estimate
    9-12 µm off its truth and made a match share of 0.85, under the verdict's 0.9 (the domain
    run's trials 7, 24 and 48 failed "the scan matches its reference too little", the
    standing cores within 3 µm / 0.05° of their goal);
    now registered without them: within 10 µm of the truth, and a share the verdict takes."""
    setup = lying_core
    estimator = setup.reference.estimator
    obs = estimator.observability()
    assert obs is not None and obs.free  # its roll about its long axis is left out
    rig = setup.rig
    prev = _truth_now(setup)
    errors_um, shares = [], []
    for _ in range(3):
        scan = acquire(
            scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration
        )
        est = estimator.estimate(
            scan.volume, platform_plane_hint=scan.hint, previous_T_oct_sample=prev
        )
        beyond = beyond_extent(estimator.reference, est.points_mm, T_oct_sample=est.T_oct_sample)
        assert beyond is not None and 0.05 < beyond.mean() <= MAX_SHARE  # the case at issue
        determined, _ = obs.split(pose_error(_truth_now(setup), est.T_oct_sample))
        errors_um.append(1000.0 * float(np.linalg.norm(determined[:3])))
        shares.append(est.quality.match_share)
        prev = est.T_oct_sample
    assert max(errors_um) <= 10.0, errors_um
    assert min(shares) >= estimator.verify.verdict_share, shares
