"""In-scan motion read against the registered reference (issue 21, point 2;
``server/estimation/motion_fit.py``): where the sample fills the B-scans and the hexapod has
tilted the platform, the surface's own B-scan consistency took the branch's shape for motion
and its correction put the estimate 0.1-0.24° off (full scans and windows on opposite sides:
the fast verdict never earned, the artefacts set's test 12 failed at 0.22°)."""

from __future__ import annotations

import numpy as np
import pytest

from server.devices.presets import PRESETS, grid_window
from server.devices.sim.rig import SimulatedRig
from server.estimation.estimator import PoseEstimator, make_reference
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint

POSE = [4.5, 4.0, 0.9, -3.0, 4.0, 25.0]


@pytest.fixture(scope="module")
def tilted() -> tuple[SimulatedRig, PoseEstimator, np.ndarray]:
    """The branch's reference with the hexapod at home; then the hexapod turned by 12° and
    8° (its platform tilted under the sample) and the sample put back at its reference pose
    on it, vibrating as the artefacts set's test 12 does (0.8 µm rms at 25 Hz)."""
    rig = SimulatedRig(preset="full", sample="branch", seed=3, realism="rig")
    rig.place_sample_at_pose(POSE)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = make_reference(
        rig.scanner.acquire(), params=SegmentationParams(), platform_plane_hint=hint
    )
    T_ref_true = rig.true_T_oct_sample()
    rig.hexapod.move_relative(translation_mm=[0.0, 0.0, 0.0], rotation_deg=[12.0, -8.0, 0.0])
    rig.place_sample(T_oct_sample=T_ref_true)
    rig.set_artefacts({"motion": {"vibration_um": 0.8, "vibration_hz": 25.0}})
    estimator = PoseEstimator(method="pca+icp", params=SegmentationParams(), reference=reference)
    return rig, estimator, reference.T_oct_sample


def _rotation_off_deg(
    rig: SimulatedRig, estimator: PoseEstimator, T_ref: np.ndarray, pattern
) -> float:
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    est = estimator.estimate(rig.scanner.acquire_pattern(pattern), platform_plane_hint=hint)
    assert est.quality.matched, est.quality
    return float(np.linalg.norm(pose_error(est.T_oct_sample, T_ref)[3:]))


def test_a_still_sample_on_a_tilted_platform_reads_its_reference_pose(tilted) -> None:
    """Full scans and windows of the still branch all read its reference pose within 0.03°
    (the motion corrected against the reference: 0.002-0.011° measured at the full preset;
    the surface's own correction: 0.09-0.13° on full scans, 0.10-0.24° on windows)."""
    rig, estimator, T_ref = tilted
    preset = PRESETS["full"]
    full = [_rotation_off_deg(rig, estimator, T_ref, preset) for _ in range(2)]
    # The window the fast strategy takes: the sample's box and 0.4 mm around it.
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    P = estimator.estimate(rig.scanner.acquire_pattern(preset), platform_plane_hint=hint).points_mm
    lo, hi = P[:, :2].min(axis=0) - 0.4, P[:, :2].max(axis=0) + 0.4
    window = grid_window(preset, lo_mm=(lo[0], lo[1]), hi_mm=(hi[0], hi[1]))
    windows = [_rotation_off_deg(rig, estimator, T_ref, window) for _ in range(2)]
    assert max(full + windows) < 0.03, (full, windows)


def test_a_deformation_is_not_taken_for_motion() -> None:
    """A shape the reference does not have (a 10 µm rms deformation) reads as per-B-scan
    offsets too, but they take little of the residuals' spread away (0.01-0.31 measured on
    the deformed fly and branch, against 0.74-0.93 for 1.5-3 µm of vibration): not corrected."""
    from server.devices.sim.changes import apply_changes
    from server.estimation.motion_fit import MIN_EXPLAINED, MIN_RMS_UM, read_motion

    rig = SimulatedRig(preset="half", sample="fly", seed=2, realism="rig")
    rig.place_sample_at_pose(POSE)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = make_reference(
        rig.scanner.acquire(), params=SegmentationParams(), platform_plane_hint=hint
    )
    deformed = apply_changes(rig.sample, [{"deform": {"amplitude_um": 10.0}}])
    rig.place_sample_at_pose(POSE, sample=deformed)
    estimator = PoseEstimator(method="pca+icp", params=SegmentationParams(), reference=reference)
    est = estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
    dy_mm = PRESETS["half"].voxel_size_um[1] / 1000.0
    reading = read_motion(reference, est.points_mm, T_oct_sample=est.T_oct_sample, dy_mm=dy_mm)
    assert reading is not None and reading.explained < MIN_EXPLAINED, reading
    m = est.artefacts.motion if est.artefacts is not None else None
    assert m is None or not m.corrected or m.rms_um < MIN_RMS_UM, m


@pytest.mark.parametrize("seed", [0, 1])
def test_the_per_bscan_medians_are_the_plain_ones(seed: int) -> None:
    """``fast.groups.bin_medians`` against ``motion_fit._medians`` (a lexsort): the same to the
    bit, bins with too few points NaN, an empty bin and a missing last bin included."""
    from server.estimation import motion_fit
    from server.estimation.fast.groups import bin_medians

    rng = np.random.default_rng(seed)
    b = rng.integers(0, 80, 5000)
    b = b[(b != 7) & (b != 79)]  # an empty bin, the last one too
    b[:3] = 11  # and a lone bin's few among the many
    b[b == 11] = np.where(rng.random((b == 11).sum()) < 0.9, 12, 11)
    v = np.round(rng.normal(0.0, 2.0, len(b)), 1)  # ties too
    want = motion_fit._medians(b, v, 81)
    got = bin_medians(b, v, 81, min_count=motion_fit.MIN_POINTS)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.array_equal(got[~np.isnan(got)], want[~np.isnan(want)])
    assert np.isnan(want[[7, 79, 80]]).all()
