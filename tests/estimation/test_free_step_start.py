"""A standing core's first window after a whole step from a coarse look (issue 24's domain run,
seed 1, trial 176): the loop warm-starts the estimate from the last accepted one, taken before
the step; a shape with a free roll is registered from that start alone (its PCA frames turn
along the roll), and on a new grid the start moved by the cloud's displacement was dropped, so
ICP began ~0.4 mm off a 1.4 mm core, matched nothing, and the job failed "the scan matched
nothing of the reference" with the core standing within reach."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import TrialRig, trial_rig
from server.bench.trials import Trial
from server.devices.presets import get_preset, grid_window, lateral_pattern
from server.geometry.transforms import FloatArray, invert_T, pose_error, rotation_from_theta_u
from server.servo.observe import acquire


def _truth_now(setup: TrialRig) -> FloatArray:
    """The sample's true pose now in the reference's measured convention (its PCA frame)."""
    X = invert_T(setup.T_ref_true) @ setup.reference.T_oct_sample
    return setup.rig.true_T_oct_sample() @ X


@pytest.fixture(scope="module")
def standing_core() -> TrialRig:
    """The domain run's trial 176 (``random_putback_trials(176, seed=1)[175]``, its poses
    written out: the draw takes ~25 s): a standing core put back 0.47 mm off, tilted 4.3° and
    turned 10.7° about z."""
    trial = Trial(
        test=176,
        sample="standing-core",
        lambda_t=3.0,
        lambda_r=0.52,
        reference_pose=(3.4333, 4.0351, 1.138, 6.3529, 4.5412, 150.725),
        initial_pose=(3.5763, 3.6443, 0.9289, 0.9262, 3.5524, 140.0377),
    )
    return trial_rig(trial, method="pca+icp", preset="half", realism="rig")


def test_a_free_shapes_window_after_a_whole_step_matches(standing_core: TrialRig) -> None:
    """The coarse look's estimate, then the sample stepped to its reference but for a turn
    about z (the roll the shape leaves free, as the loop's dead-beat step leaves it), then a
    window of the reference's grid around it, estimated from the look's estimate as the loop
    passes it: on the code before, it matched nothing (no pose; share 0.10, ICP fitness 0);
    now it matches, within 10 µm and 0.5° of the truth on the DoF the shape determines."""
    setup = standing_core
    rig, estimator = setup.rig, setup.reference.estimator
    obs = estimator.observability()
    assert obs is not None and obs.free  # the case at issue: the roll about its axis is free
    half = get_preset("half")
    look = acquire(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        pattern=lateral_pattern(half, 2),
    )
    first = estimator.estimate(look.volume, platform_plane_hint=look.hint)
    assert first.quality.matched
    T_reference = estimator.reference.T_oct_sample if estimator.reference is not None else None
    assert T_reference is not None
    determined, _ = obs.split(pose_error(T_reference, first.T_oct_sample))
    assert 1000.0 * np.linalg.norm(determined[:3]) > 300.0  # far: a whole step follows

    # The step: the sample at its reference but turned 10° about z about its centre.
    T_goal = setup.T_ref_true.copy()
    T_goal[:3, :3] = rotation_from_theta_u(np.deg2rad([0.0, 0.0, 10.0])) @ T_goal[:3, :3]
    rig.place_sample(T_oct_sample=T_goal)
    ref_points = estimator.reference.points_mm if estimator.reference is not None else None
    assert ref_points is not None
    lo, hi = ref_points[:, :2].min(axis=0) - 0.4, ref_points[:, :2].max(axis=0) + 0.4
    window = grid_window(half, lo_mm=(lo[0], lo[1]), hi_mm=(hi[0], hi[1]))
    scan = acquire(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        pattern=window,
    )
    est = estimator.estimate(
        scan.volume, platform_plane_hint=scan.hint, previous_T_oct_sample=first.T_oct_sample
    )
    q = est.quality
    assert q.matched, (q.match_share, q.reference_coverage, q.icp_fitness)
    assert est.free is not None  # the truth split as the domain run judges it (its refined axis)
    determined, _ = est.free.observability.split(pose_error(_truth_now(setup), est.T_oct_sample))
    assert 1000.0 * np.linalg.norm(determined[:3]) <= 10.0, determined
    # One window with the roll still held ~10° off: its tilt reads 0.15-0.3° off (the held
    # roll's bias, which later scans and the bound carry); a wrong minimum is degrees off.
    assert np.linalg.norm(determined[3:]) <= 0.5, determined
    assert q.match_share is not None and q.match_share >= estimator.verify.verdict_share
