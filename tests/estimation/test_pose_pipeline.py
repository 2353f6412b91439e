"""The pose pipeline: C-scan → surface → segmentation → PCA pose (→ ICP), SPEC §2.

Test volumes come from ``tests/kits/synth.py`` (ray-cast meshes, synthesised A-scans); small
grids keep the suite fast. The full-size timing benchmark is marked slow.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)
from scipy.spatial.transform import Rotation

from server.devices.presets import PRESETS
from server.estimation.estimator import PoseEstimator, make_reference
from server.estimation.icp import IcpParams, ReferenceModel, register
from server.estimation.icp_pose import initialisations, refine_pose
from server.estimation.segmentation import (
    Plane,
    SegmentationParams,
    binary_opening,
    median_filter,
    segment,
)
from server.estimation.surface import extract_surface
from server.geometry.pca import pca_frame
from server.geometry.transforms import apply_T, invert_T, make_T

# The synthetic volumes (tests/kits/synth.py) have a bulk onset and no surface peak: the
# threshold crossing is their depth (the default, "peak", suits a reflecting surface).
PARAMS = SegmentationParams(surface_depth="crossing")
QUARTER = PRESETS["quarter"]


@pytest.fixture(scope="module")
def ref_cloud() -> np.ndarray:
    return synth.blob_cloud()


@pytest.fixture(scope="module")
def ref_model(ref_cloud: np.ndarray) -> ReferenceModel:
    return ReferenceModel(ref_cloud)


def _hint(T_oct_platform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T_oct_platform[:3, 3], T_oct_platform[:3, 2]


# -- PCA pose -------------------------------------------------------------------------------
def test_pca_recovers_random_rigid_motions(ref_cloud: np.ndarray) -> None:
    """Sign and order of the axes are fixed by the data: the PCA frame of a moved cloud is
    the moved PCA frame, for rotations up to 30° about any axis."""
    est = PoseEstimator(method="pca", params=PARAMS)
    T0 = est.estimate_points(ref_cloud).T_oct_sample
    rng = np.random.default_rng(7)
    for _ in range(40):
        D = synth.random_motion(rng, max_deg=30.0, max_mm=2.0, about=ref_cloud.mean(axis=0))
        got = est.estimate_points(apply_T(D, ref_cloud))
        dt_um, dr_deg = synth.pose_errors(D @ T0, got.T_oct_sample)
        assert dt_um < 1e-6
        assert dr_deg < 1e-7
        assert not got.quality.degenerate


def test_pca_pose_from_volumes_follows_the_sample() -> None:
    """End to end on synthetic C-scans (quarter preset): the PCA pose moves with the sample
    (re-sampled, with speckle and noise) to within the coarse grid's accuracy (the fixed
    80 µm grid samples the rotated outline differently: ~1° about the normal here; the
    paper's own figure is 0.41 ± 0.16° at 20 µm)."""
    T_a = make_T(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.2, -0.3, 0.0])
    T_b = make_T(Rotation.from_euler("z", 19, degrees=True).as_matrix(), [0.6, 0.1, 0.0])
    sa, va = synth.quarter_volume(T_platform_sample=T_a, seed=1)
    sb, vb = synth.quarter_volume(T_platform_sample=T_b, seed=2)
    est = PoseEstimator(method="pca", params=PARAMS)
    ea = est.estimate(va, platform_plane_hint=_hint(sa.T_oct_platform))
    eb = est.estimate(vb, platform_plane_hint=_hint(sb.T_oct_platform))
    D = sb.T_oct_sample_mesh @ invert_T(sa.T_oct_sample_mesh)  # the true motion
    dt_um, dr_deg = synth.pose_errors(D @ ea.T_oct_sample, eb.T_oct_sample)
    assert dt_um < 20.0
    assert dr_deg < 1.5
    assert ea.quality.n_points > 500
    assert not ea.quality.touches_fov_border
    assert set(ea.timings_s) >= {"surface", "segment", "pca", "total"}
    assert "icp" not in ea.timings_s  # the paper's method has no ICP stage to time


def test_disc_is_degenerate_and_blob_is_not() -> None:
    est = PoseEstimator(method="pca", params=PARAMS)
    T_mesh = synth.T_OP_CLOUD @ make_T(None, [0.0, 0.0, 0.1])
    hits = synth.cast(
        [(synth.transformed(synth.disc_mesh(), T_mesh), synth.TISSUE)],
        synth.CLOUD_SHAPE,
        synth.CLOUD_VOXEL,
    )
    ok = hits.returns()
    X, Y = synth.grid_centres_mm(synth.CLOUD_SHAPE, synth.CLOUD_VOXEL)
    disc = np.column_stack([X[ok], Y[ok], hits.depth_mm[ok]])
    q = est.estimate_points(disc).quality
    assert q.degenerate
    assert q.eigen_ratios[0] < 1.05
    assert not est.estimate_points(synth.blob_cloud()).quality.degenerate


def test_cloud_cut_by_the_field_of_view_is_flagged() -> None:
    est = PoseEstimator(method="pca", params=PARAMS)
    inside, v_in = synth.quarter_volume(T_platform_sample=make_T(None, [0.0, 0.0, 0.0]))
    assert not est.estimate(
        v_in, platform_plane_hint=_hint(inside.T_oct_platform)
    ).quality.touches_fov_border
    # Lateral: the blob's end past the grid's x = 0 edge.
    edge, v_edge = synth.quarter_volume(T_platform_sample=make_T(None, [-3.6, 0.0, 0.0]))
    q = est.estimate(v_edge, platform_plane_hint=_hint(edge.T_oct_platform)).quality
    assert q.touches_fov_border
    assert q.n_points > 100
    # Depth: the platform so high that the blob's top is above z = 0 (cut off there).
    top, v_top = synth.quarter_volume(T_platform_sample=np.eye(4), depth_mm=0.9)
    assert np.nanmin(top.hits.depth_mm) < 0.0
    assert est.estimate(
        v_top, platform_plane_hint=_hint(top.T_oct_platform)
    ).quality.touches_fov_border


def test_too_few_points_gives_a_nan_pose_not_an_exception() -> None:
    rng = np.random.default_rng(0)
    noise = synth.Hits(
        depth_mm=np.full((20, 20), np.nan),
        label=np.zeros((20, 20), np.int8),
        cos_incidence=np.ones((20, 20)),
    )
    vol = synth.render(noise, (20, 20, 64), (80.0, 80.0, 13.84), seed=int(rng.integers(100)))
    e = PoseEstimator(method="pca", params=PARAMS).estimate(vol)
    assert e.quality.n_points == 0
    assert e.quality.degenerate
    assert np.isnan(e.T_oct_sample).all()


# -- surface extraction ---------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["quarter", "half", "full"])
def test_surface_of_a_plane_within_a_voxel_and_sub_voxel(preset: str) -> None:
    """The threshold tool fires in the PSF's tail, a constant distance above the surface
    (it cancels between reference and current scans): the detected depth is within a
    voxel of that crossing, and the interpolation beats the voxel quantisation."""
    vs = PRESETS[preset].voxel_size_um
    dz = vs[2] / 1000.0
    shape = (60, 60, 300)
    hits = synth.plane_hits(shape, vs, depth_mm=0.4, slope=(0.06, 0.025))
    vol = synth.render(hits, shape, vs, seed=3)
    sm = extract_surface(vol.data, vs, threshold=100, run_length=3, strong_threshold=200)
    assert sm.valid.all()
    level = synth.LOOKS[synth.TISSUE].surface_level + 2.5 * 20 * np.log10(hits.cos_incidence[0, 0])
    offset = synth.onset_offset_mm(level=level, threshold=100, dz_mm=dz)
    assert -5.0 * synth.axial_sigma_mm(dz) < offset < 0.0  # within the PSF's tail
    err_vox = (sm.depth_mm - hits.depth_mm - offset) / dz
    assert abs(np.median(err_vox)) < 0.5
    refined = np.mean(np.abs(err_vox - np.median(err_vox)))
    integer_vox = ((sm.k_index + 0.5) * dz - hits.depth_mm) / dz
    quantised = np.mean(np.abs(integer_vox - np.median(integer_vox)))
    assert refined < 0.2
    assert refined < 0.6 * quantised
    # Points: the voxel-centre convention, (i + 0.5)·pitch.
    pts, ij = sm.points()
    assert np.allclose(pts[:, 0], (ij[:, 0] + 0.5) * vs[0] / 1000.0)


def test_isolated_bright_speckle_above_the_surface_is_ignored() -> None:
    vs = QUARTER.voxel_size_um
    shape = (50, 50, 200)
    hits = synth.plane_hits(shape, vs, depth_mm=1.5)
    vol = synth.render(hits, shape, vs, seed=4)
    clean = extract_surface(vol.data, vs, threshold=100, run_length=3, strong_threshold=200)
    rng = np.random.default_rng(5)
    noisy = vol.data.copy()
    k_surface = int(1.5 / (vs[2] / 1000.0))
    # In most A-scans, one or two bright groups (a voxel or a pair, above the threshold but
    # not "strong") well above the surface, apart from each other.
    for i, j in np.argwhere(rng.random((50, 50)) < 0.8):
        for k in rng.choice(
            np.arange(5, k_surface - 10, 4), size=rng.integers(1, 3), replace=False
        ):
            noisy[i, j, k : k + rng.integers(1, 3)] = rng.integers(101, 200)
    got = extract_surface(noisy, vs, threshold=100, run_length=3, strong_threshold=200)
    np.testing.assert_array_equal(got.k_index, clean.k_index)
    # Without the run, the same speckle would pull the surface up in many A-scans.
    naive = extract_surface(noisy, vs, threshold=100, run_length=1)
    assert np.mean(naive.k_index < clean.k_index - 5) > 0.3
    # A run reaching the end of an A-scan is not read into the next one.
    tail = np.zeros((2, 1, 8), np.uint8)
    tail[0, 0, 6:] = 255
    tail[1, 0, :] = 0
    assert extract_surface(tail, vs, threshold=100, run_length=3).k_index.ravel().tolist() == [
        -1,
        -1,
    ]


# -- segmentation ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cluttered() -> tuple[synth.Scene, object, np.ndarray]:
    """Platform (tilted) + blob (low on it) + dust + holes, on a 40 µm grid."""
    shape, vs = (130, 120, 420), (40.0, 40.0, 6.92)
    T_op = synth.platform_pose(depth_mm=2.4, center_xy_mm=(2.6, 2.4), tilt_deg=(1.0, 0.6))
    T_ps = make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), [0.1, 0.0, -0.25])
    scene = synth.make_scene(
        shape, vs, T_oct_platform=T_op, T_platform_sample=T_ps, n_dust=60, seed=11
    )
    rng = np.random.default_rng(12)
    X, Y = synth.grid_centres_mm(shape, vs)
    holes = np.zeros(shape[:2], bool)
    for cx, cy in rng.uniform(0.3, 4.5, size=(6, 2)):  # tapped holes, scratches: no return
        holes |= (X - cx) ** 2 + (Y - cy) ** 2 < 0.2**2
    holes &= scene.hits.label == synth.PLATFORM
    holes |= rng.random(shape[:2]) < 0.02  # dropouts everywhere
    vol = synth.render(scene.hits, shape, vs, seed=13, dropout=holes)
    truth = scene.hits.returns() & (scene.hits.label == synth.TISSUE) & ~holes
    return scene, vol, truth


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.mark.parametrize("use_hint", [True, False])
def test_segmentation_keeps_the_sample(cluttered: tuple, use_hint: bool) -> None:
    scene, vol, truth = cluttered
    T_op = scene.T_oct_platform
    hint = None
    if use_hint:  # off by 1° and 0.2 mm, as from an imperfect hand-eye calibration
        R_err = Rotation.from_rotvec(np.deg2rad(1.0) * np.array([0.6, -0.8, 0.0])).as_matrix()
        T_hint = make_T(R_err, [0.05, -0.05, 0.2]) @ T_op
        hint = (T_hint[:3, 3], -T_hint[:3, 2])  # either sign of the normal
    sm = extract_surface(
        vol.data, vol.voxel_size_um, threshold=PARAMS.threshold, strong_threshold=200
    )
    seg = segment(sm, params=PARAMS, platform_plane_hint=hint)
    assert (scene.hits.label == synth.DUST).sum() > 20  # the dust is there to be removed
    assert _iou(seg.mask, truth) > 0.95
    assert not (seg.mask & (scene.hits.label != synth.TISSUE)).any()
    assert seg.platform is not None
    assert seg.n_components == 1
    true_n = T_op[:3, 2]
    tilt_deg = np.rad2deg(np.arccos(min(1.0, abs(seg.platform.normal @ true_n))))
    assert tilt_deg < 0.1  # refined from 1°
    assert abs((T_op[:3, 3] - seg.platform.point_mm) @ true_n) < 0.03  # mm, from 0.2
    assert seg.n_points == int(seg.mask.sum())


def test_segmentation_without_a_platform_in_view_keeps_the_sample() -> None:
    """No hint, no plane (the platform below the depth range): RANSAC declines, the sample
    is still kept; a sample's flat top is not taken for the holder."""
    shape, vs = (80, 80, 256), (80.0, 80.0, 13.84)
    T_op = synth.platform_pose(depth_mm=3.7, center_xy_mm=(3.2, 3.2))  # below 3.54 mm
    scene = synth.make_scene(
        shape, vs, T_oct_platform=T_op, T_platform_sample=np.eye(4), sample=synth.disc_mesh()
    )
    vol = synth.render(scene.hits, shape, vs, seed=2)
    seg = segment(extract_surface(vol.data, vs, threshold=100), params=PARAMS)
    truth = scene.hits.returns() & (scene.hits.label == synth.TISSUE)
    assert seg.platform is None
    assert _iou(seg.mask, truth) > 0.95


def test_median_network_matches_scipy() -> None:
    from scipy import ndimage

    img = np.random.default_rng(0).normal(size=(37, 23))
    np.testing.assert_array_equal(
        median_filter(img, 3), ndimage.median_filter(img, size=3, mode="nearest")
    )


@pytest.mark.parametrize("iterations", [1, 2])
def test_opening_matches_scipy_away_from_the_border(iterations: int) -> None:
    from scipy import ndimage

    mask = np.zeros((60, 50), bool)
    mask[5:-5, 5:-5] = np.random.default_rng(iterations).random((50, 40)) < 0.7
    expected = ndimage.binary_opening(mask, structure=np.ones((3, 3)), iterations=iterations)
    np.testing.assert_array_equal(binary_opening(mask, iterations), expected)


def test_params_round_trip_json() -> None:
    p = SegmentationParams(threshold=90, run_length=4, strong_threshold=None)
    assert SegmentationParams.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(ValueError, match="unknown"):
        SegmentationParams.from_dict({"treshold": 3})
    with pytest.raises(ValueError, match="odd"):
        SegmentationParams(median_window_px=4)


def test_plane_height_sign() -> None:
    plane = Plane.oriented([0.0, 0.0, 2.0], [0.0, 0.0, 1.0])  # given pointing down: flipped
    assert plane.height(np.array([[0.0, 0.0, 1.5]]))[0] == pytest.approx(0.5)


# -- ICP --------------------------------------------------------------------------------------
@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_icp_recovers_a_small_motion(
    ref_cloud: np.ndarray, ref_model: ReferenceModel, drop: float
) -> None:
    """≤ 3°, ≤ 0.3 mm, the current cloud re-sampled on the grid after the motion (and with
    30 % of it missing: a contiguous part): recovered to < 5 µm and < 0.02°."""
    rng = np.random.default_rng(21)
    c = ref_cloud.mean(axis=0)
    for _ in range(2):
        D = synth.random_motion(rng, max_deg=3.0, max_mm=0.3, about=c)
        cur = synth.blob_cloud(D)
        if drop:
            cur = cur[cur[:, 0] > np.quantile(cur[:, 0], drop)]
        res = register(ref_model, cur, T_init=np.eye(4))
        # The result should undo D: compare the poses of the reference frame.
        T_ref = ref_model.T_oct_sample
        dt_um, dr_deg = synth.pose_errors(D @ T_ref, invert_T(res.T_ref_cur) @ T_ref)
        assert dt_um < 5.0, (dt_um, dr_deg)
        assert dr_deg < 0.02, (dt_um, dr_deg)
        assert res.fitness > 0.95


def test_flipped_pca_init_is_rejected_for_the_previous_estimate(
    ref_model: ReferenceModel,
) -> None:
    """The sample lost its fat end since the reference: its PCA frame flips (178°).
    Method "pca" is fooled; "pca+icp" with the previous estimate rejects the PCA
    initialisation; without one, the flip candidates still find the pose."""
    rng = np.random.default_rng(3)
    T_ref = ref_model.T_oct_sample
    D = synth.random_motion(rng, max_deg=2.0, max_mm=0.2, about=T_ref[:3, 3])
    cur = synth.blob_cloud(D, cut_x_mm=0.7)  # a quarter of it lost
    T_true = D @ T_ref
    # Signed by its third moments alone (no reference to overrule a weak one), it flips.
    T_pca = pca_frame(cur, min_skewness=0.0).T_oct_sample
    _, dr_pca = synth.pose_errors(T_true, T_pca)
    assert dr_pca > 90.0  # flipped

    previous = make_T(Rotation.from_rotvec([0.0, 0.01, 0.0]).as_matrix(), [0.02, 0, 0]) @ T_true
    names = [n for n, _ in initialisations(ref_model, T_pca=T_pca, T_previous=previous)]
    assert names == ["previous"]
    est = PoseEstimator(method="pca+icp", params=PARAMS, reference=ref_model)
    got = est.estimate_points(cur, previous_T_oct_sample=previous)
    # (The estimator's own PCA signs follow the reference where the moments are weak, so its
    # PCA init is no longer flipped here and may win: what matters is the pose.)
    assert got.icp_init in {"previous", "pca"}
    dt_um, dr_deg = synth.pose_errors(T_true, got.T_oct_sample)
    assert dt_um < 5.0, (dt_um, dr_deg)
    assert dr_deg < 0.05, (dt_um, dr_deg)

    fresh = PoseEstimator(method="pca+icp", params=PARAMS, reference=ref_model)
    got = fresh.estimate_points(cur)
    assert got.icp_init is not None
    dt_um, dr_deg = synth.pose_errors(T_true, got.T_oct_sample)
    assert dt_um < 5.0, (dt_um, dr_deg)
    assert dr_deg < 0.05, (dt_um, dr_deg)


def test_memory_follows_a_large_step(ref_model: ReferenceModel) -> None:
    """The loop passes the previous estimate as it was before its last move (here 1.5 mm,
    4° ago). When the PCA frame is flipped, only the memory of the last estimate (the
    centroid-shifted previous pose) follows the step; the stale pose alone fails."""
    cur = ref_model.T_oct_sample[:3, 3]
    D = synth.random_motion(np.random.default_rng(8), max_deg=4.0, max_mm=1.5, about=cur)
    moved = synth.blob_cloud(D, cut_x_mm=0.7)
    est = PoseEstimator(method="pca+icp", params=PARAMS, reference=ref_model)
    first = est.estimate_points(synth.blob_cloud(cut_x_mm=0.7))
    got = est.estimate_points(moved, previous_T_oct_sample=first.T_oct_sample)
    T_true = D @ first.T_oct_sample
    dt_um, dr_deg = synth.pose_errors(T_true, got.T_oct_sample)
    assert dt_um < 5.0, (dt_um, dr_deg)
    assert dr_deg < 0.05, (dt_um, dr_deg)
    # A flipped PCA frame (signed by the moments alone): with the stale previous pose only,
    # ICP fails; with the previous pose shifted by the centroid's motion, it follows.
    T_flip = pca_frame(moved, min_skewness=0.0).T_oct_sample
    assert synth.pose_errors(T_true, T_flip)[1] > 90.0
    stale, _ = refine_pose(ref_model, moved, T_pca=T_flip, T_previous=first.T_oct_sample)
    assert synth.pose_errors(T_true, stale)[0] > 100.0
    shifted = first.T_oct_sample.copy()
    shifted[:3, 3] += moved.mean(axis=0) - synth.blob_cloud(cut_x_mm=0.7).mean(axis=0)
    T, res = refine_pose(
        ref_model, moved, T_pca=T_flip, T_previous=first.T_oct_sample, T_shifted=shifted
    )
    assert res.init == "previous-shifted"
    assert synth.pose_errors(T_true, T)[0] < 5.0


def test_refine_pose_matches_estimator(ref_model: ReferenceModel, ref_cloud: np.ndarray) -> None:
    T, res = refine_pose(ref_model, ref_cloud, T_pca=ref_model.T_oct_sample)
    assert synth.pose_errors(ref_model.T_oct_sample, T)[0] < 1.0
    assert res.candidates == 4


# -- estimator end to end -------------------------------------------------------------------
def test_pca_icp_estimator_on_volumes() -> None:
    """Reference and current C-scans (quarter preset, dust, speckle): "pca+icp" is more
    accurate than "pca" and reports its fit."""
    T_a = make_T(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.2, -0.3, 0.0])
    T_b = make_T(Rotation.from_euler("zx", [18, 1.5], degrees=True).as_matrix(), [0.5, 0.0, 0])
    sa, va = synth.quarter_volume(T_platform_sample=T_a, seed=1, n_dust=20)
    sb, vb = synth.quarter_volume(T_platform_sample=T_b, seed=2, n_dust=20)
    ref = make_reference(va, params=PARAMS, platform_plane_hint=_hint(sa.T_oct_platform))
    assert ref.n_points > 500
    D = sb.T_oct_sample_mesh @ invert_T(sa.T_oct_sample_mesh)
    errors = {}
    for method in ("pca", "pca+icp"):
        est = PoseEstimator(method=method, params=PARAMS, reference=ref)
        e = est.estimate(vb, platform_plane_hint=_hint(sb.T_oct_platform))
        errors[method] = synth.pose_errors(D @ ref.T_oct_sample, e.T_oct_sample)
        assert e.method == method
        assert e.points_mm.shape == (e.quality.n_points, 3)
    dt_um, dr_deg = errors["pca+icp"]
    assert dt_um < 10.0, errors
    assert dr_deg < 0.1, errors
    assert dr_deg < errors["pca"][1]


def test_on_the_oct_simulator() -> None:
    """The default parameters on the project's simulator (quarter preset, the fly): the kept
    points are the sample's, and ICP follows a small hexapod move."""
    rig_mod = pytest.importorskip("server.devices.sim.rig")
    loop_mod = pytest.importorskip("server.servo.loop")
    try:
        rig = rig_mod.SimulatedRig(preset="quarter", sample="fly", seed=1)
        rig.place_sample_randomly(seed=4)
        v0 = rig.scanner.acquire()
        hits = rig.scanner.last_hits
        fly = hits.body_index == hits.body_names.index("fly")
    except (AttributeError, TypeError, ValueError) as exc:  # the simulator's API moved on
        pytest.skip(f"simulator API: {exc}")

    def hint() -> tuple[np.ndarray, np.ndarray]:
        return loop_mod.platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())

    sm = extract_surface(
        v0.data, v0.voxel_size_um, threshold=PARAMS.threshold, run_length=PARAMS.run_length
    )
    seg = segment(sm, params=PARAMS, platform_plane_hint=hint())
    assert seg.n_points > 150
    assert not (seg.mask & ~fly).any()
    assert _iou(seg.mask, fly & sm.valid) > 0.8
    ref = make_reference(v0, params=PARAMS, platform_plane_hint=hint())
    T0 = rig.true_T_oct_sample()
    rig.hexapod.move_relative(translation_mm=[0.2, -0.1, 0.05], rotation_deg=[0.3, -0.5, 1.0])
    e = PoseEstimator(params=PARAMS, reference=ref).estimate(
        rig.scanner.acquire(), platform_plane_hint=hint()
    )
    D = rig.true_T_oct_sample() @ invert_T(T0)
    dt_um, dr_deg = synth.pose_errors(D @ ref.T_oct_sample, e.T_oct_sample)
    assert dt_um < 15.0, dt_um  # measured 5 µm, 0.07° (~300 points at 80 µm)
    assert dr_deg < 0.3, dr_deg


def test_estimator_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError, match="reference"):
        PoseEstimator(method="pca+icp", params=PARAMS)
    with pytest.raises(ValueError, match="iteration count"):
        IcpParams(max_correspondence_mm=(0.1,), max_iterations=(1, 2))


@pytest.mark.slow
def test_full_size_timings() -> None:
    """A full 400 x 450 x 1024 C-scan: stage timings (printed; never asserted: the machine
    is shared) and the accuracy at the paper's grid (speckle, incidence-dependent detection:
    ICP lands within ~0.003-0.03° here, PCA within a few tenths)."""
    full = PRESETS["full"]
    T_op = synth.platform_pose(depth_mm=2.8, center_xy_mm=(4.0, 4.5), tilt_deg=(1.0, -0.5))
    poses = [
        make_T(Rotation.from_euler("z", z, degrees=True).as_matrix(), t)
        for z, t in ((20, [0.3, -0.2, 0.0]), (22, [0.35, -0.25, 0.0]))
    ]
    scenes = [
        synth.make_scene(
            full.shape, full.voxel_size_um, T_oct_platform=T_op, T_platform_sample=T, n_dust=30
        )
        for T in poses
    ]
    vols = [
        synth.render(s.hits, full.shape, full.voxel_size_um, seed=i) for i, s in enumerate(scenes)
    ]
    ref = make_reference(vols[0], params=PARAMS, platform_plane_hint=_hint(T_op))
    D = scenes[1].T_oct_sample_mesh @ invert_T(scenes[0].T_oct_sample_mesh)
    for method in ("pca", "pca+icp"):
        est = PoseEstimator(method=method, params=PARAMS, reference=ref)
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            e = est.estimate(vols[1], platform_plane_hint=_hint(T_op))
            runs.append((time.perf_counter() - t0, e))
        wall, e = min(runs, key=lambda r: r[0])
        stages = ", ".join(f"{k} {v * 1000:.1f}" for k, v in e.timings_s.items())
        print(f"\n{method}: best of 5 {wall * 1000:.1f} ms ({stages} ms), n = {e.quality.n_points}")
        dt_um, dr_deg = synth.pose_errors(D @ ref.T_oct_sample, e.T_oct_sample)
        assert dt_um < (20.0 if method == "pca" else 5.0)
        assert dr_deg < (0.5 if method == "pca" else 0.05), (method, dt_um, dr_deg)
