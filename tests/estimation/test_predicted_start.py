"""ICP's start where the robot went (issue 24, the domain run's seed 2, trial 24): a standing
core's scan after a whole step was registered from the last accepted estimate, taken ~1 mm
and 0.5° away before the step; the shape leaves its roll free, so no PCA frame offers a start
nearer, it matched nothing, and the next two scans (no move after a scan not used) started
from the same place: "3 scans in a row not used". The loop now passes the estimate moved by
the step it commanded (the gate's prediction), and ICP starts from it first."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import TrialRig, trial_rig
from server.bench.trials import Trial
from server.devices.presets import get_preset, lateral_pattern
from server.geometry.transforms import FloatArray, invert_T, pose_error, rotation_from_theta_u
from server.servo.observe import Acquisition, acquire


@pytest.fixture(scope="module")
def standing_core() -> TrialRig:
    """The trial's standing core (``random_putback_trials(24, seed=2)[23]``'s reference pose),
    put back at its reference pose: the scan is of where a whole step takes it."""
    pose = (3.9702, 4.3021, 0.7484, -0.6375, -0.7199, 26.8419)
    trial = Trial(
        test=24,
        sample="standing-core",
        lambda_t=3.0,
        lambda_r=0.52,
        reference_pose=pose,
        initial_pose=pose,
    )
    return trial_rig(trial, method="pca+icp", preset="half", realism="rig")


def _look(setup: TrialRig) -> Acquisition:
    half = get_preset("half")
    rig = setup.rig
    return acquire(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        pattern=lateral_pattern(half, 2),
    )


def _truth(setup: TrialRig) -> FloatArray:
    X = invert_T(setup.T_ref_true) @ setup.reference.T_oct_sample
    return setup.rig.true_T_oct_sample() @ X


def test_a_scan_after_a_whole_step_registers_from_the_prediction(standing_core: TrialRig) -> None:
    """The last accepted estimate 1.0 mm and 2° from where the step took the core (and not the
    estimator's own last one: no start of its memory either), the prediction 18 µm off (the
    step lands off by the hand-eye error): from the previous estimate alone the scan matches
    nothing; with the prediction it matches, within 10 µm and 0.2° on the tilts."""
    setup = standing_core
    estimator = setup.reference.estimator
    first = _look(setup)
    assert estimator.estimate(first.volume, platform_plane_hint=first.hint).quality.matched
    T_true = _truth(setup)
    previous = T_true.copy()
    previous[:3, 3] += [0.8, 0.6, 0.0]
    previous[:3, :3] = rotation_from_theta_u(np.deg2rad([2.0, 1.0, 0.0])) @ previous[:3, :3]
    predicted = T_true.copy()
    predicted[:3, 3] += [0.015, -0.01, 0.0]

    scan = _look(setup)
    alone = estimator.estimate(
        scan.volume, platform_plane_hint=scan.hint, previous_T_oct_sample=previous
    )
    assert not alone.quality.matched  # the case at issue: that start is out of ICP's reach

    scan = _look(setup)
    est = estimator.estimate(
        scan.volume,
        platform_plane_hint=scan.hint,
        previous_T_oct_sample=previous,
        predicted_T_oct_sample=predicted,
    )
    assert est.quality.matched
    err = pose_error(_truth(setup), est.T_oct_sample)
    assert 1000.0 * np.linalg.norm(err[:3]) < 10.0, err
    assert np.all(np.abs(err[3:5]) < 0.2), err  # the roll about its axis (e3) is free
