"""The simulated rig: placements, ground truth and the controller's perturbed calibration."""

from __future__ import annotations

import numpy as np
import pytest

from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.geometry.transforms import invert_T, pose_error, pose_to_T, theta_u


@pytest.fixture(scope="module")
def rig() -> SimulatedRig:
    return SimulatedRig(preset="quarter", sample="branch", seed=3)


def test_placement_sets_the_true_sample_frame(rig: SimulatedRig) -> None:
    pose = [5.19, 1.6, 0.304, 11.782, -0.167, -8.586]  # table2 test 3's reference
    T = rig.place_sample_at_pose(pose)
    np.testing.assert_allclose(T, pose_to_T(pose), atol=1e-9)
    np.testing.assert_allclose(rig.true_T_oct_sample(), pose_to_T(pose), atol=1e-9)


def test_sample_moves_rigidly_with_the_platform(rig: SimulatedRig) -> None:
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, 0.0, 10.0])
    before = rig.true_T_oct_sample()
    platform_before = rig.true_T_oct_platform()
    rig.hexapod.move_relative(translation_mm=[0.5, -0.3, 0.2], rotation_deg=[0.0, 0.0, 3.0])
    after = rig.true_T_oct_sample()
    platform_after = rig.true_T_oct_platform()
    # The sample's pose relative to the platform is the placement: unchanged by the move.
    np.testing.assert_allclose(
        invert_T(platform_before) @ before, invert_T(platform_after) @ after, atol=1e-9
    )
    angle = np.rad2deg(np.linalg.norm(theta_u(after[:3, :3] @ before[:3, :3].T)))
    assert angle == pytest.approx(3.0, abs=0.01)
    rig.hexapod.move_absolute(np.zeros(6))


def test_calibration_error_has_the_requested_size() -> None:
    rig = SimulatedRig(preset="quarter", calibration_error=CalibrationError(1.0, 0.2, seed=5))
    err = pose_error(rig.T_oct_base_true, rig.calibration)
    R_err = rig.calibration[:3, :3] @ rig.T_oct_base_true[:3, :3].T
    assert np.rad2deg(np.linalg.norm(theta_u(R_err))) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(rig.calibration[:3, 3] - R_err @ rig.T_oct_base_true[:3, 3]) == (
        pytest.approx(0.2, abs=1e-9)
    )
    assert np.any(np.abs(err) > 0.05)  # the controller really is given a wrong estimate
    perfect = SimulatedRig(preset="quarter")
    np.testing.assert_allclose(perfect.calibration, perfect.T_oct_base_true)


def test_what_the_scanner_sees_is_the_placed_sample(rig: SimulatedRig) -> None:
    T = rig.place_sample_at_pose([4.0, 4.5, 1.0, 0.0, 0.0, 0.0])
    rig.scanner.acquire()
    hits = rig.scanner.last_hits
    assert hits is not None
    on_sample = hits.body_index == hits.body_names.index(rig.sample.name)
    dx, dy, _ = (s / 1000 for s in rig.preset.voxel_size_um)
    ii, jj = np.nonzero(on_sample)
    centre = np.array([(ii.mean() + 0.5) * dx, (jj.mean() + 0.5) * dy])
    # The visible surface's centroid is the sample frame's origin (canonical PCA frame).
    np.testing.assert_allclose(centre, T[:2, 3], atol=0.1)
    assert np.nanmean(hits.depth_mm[on_sample]) == pytest.approx(T[2, 3], abs=0.05)


def test_random_placement_stays_in_view() -> None:
    from server.devices.sim.samples import visible_margin_mm

    rig = SimulatedRig(preset="quarter", sample="ant")
    for seed in range(5):
        T = rig.place_sample_randomly(seed=seed)
        assert visible_margin_mm(rig.sample, T_oct_sample=T) > 0.0
