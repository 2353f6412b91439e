"""A steep wall the reference never showed is left out of an estimate's match share (issue 24:
the standing-core subset, seed 2, trial 4, failed "matches its reference too little for a
verdict" with the core standing at its reference on every DoF its shape tells). The core
stands ~13° off the beam, so one side of its wall is seen at grazing incidence; the estimate
holds the roll the shape does not tell at the reference's, so a put-back rolled about the
core's axis lays the wall it shows onto a part of the reference's wall that the reference scan
did not return. Those steep points (a quarter of the cloud) found no reference surface near and
the share read 0.76-0.79 against the verdict's 0.9, while every flat point matched."""

from __future__ import annotations

import numpy as np
import pytest
from kits.put_back import loop_estimates

from server.bench.demo import TrialRig, trial_rig
from server.bench.trials import Trial
from server.estimation.verify import VerifyParams
from server.geometry.transforms import rotation_from_theta_u


@pytest.fixture(scope="module")
def standing_core() -> TrialRig:
    """The standing-core subset's trial 4 (``random_putback_trials(4, seed=2,
    shapes=["standing-core"])[3]``, its poses written out)."""
    trial = Trial(
        test=4,
        sample="standing-core",
        lambda_t=3.0,
        lambda_r=0.52,
        reference_pose=(4.5089, 4.1689, 0.537, 4.0728, 6.6284, -49.7422),
        initial_pose=(2.8896, 5.4502, 0.8258, 2.6941, 10.089, -38.7781),
    )
    return trial_rig(trial, method="pca+icp", preset="half", realism="rig")


def test_a_rolled_cores_grazing_wall_does_not_fail_the_match(standing_core: TrialRig) -> None:
    """The core at its reference pose turned 15° about the beam: each half scan estimated
    from the last estimate (as the loop does) matches at the verdict's share at least (the
    code before: 0.76-0.79)."""
    setup = standing_core
    rig = setup.rig
    T = setup.T_ref_true.copy()
    T[:3, :3] = rotation_from_theta_u(np.deg2rad([0.0, 0.0, 15.0])) @ T[:3, :3]
    rig.place_sample(T_oct_sample=T)
    shares = [est.quality.match_share for est in loop_estimates(setup, scans=3)]
    assert min(shares[1:]) >= VerifyParams().verdict_share, shares
