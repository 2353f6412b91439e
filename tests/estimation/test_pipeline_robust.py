"""The pose pipeline under a harder scanner and a changed sample (issue 9, point 3): the
threshold from each volume's noise floor, specular artefacts rejected, a scale-aware trimmed
registration, the changed flag and the change map. Synthetic volumes and clouds only."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from kits import synth

from server.devices.presets import PRESETS
from server.devices.sim.changes import apply_changes
from server.devices.sim.rig import SimulatedRig
from server.devices.sim.samples import procedural_sample, visible_surface_points
from server.estimation.estimator import PoseEstimator, change_words
from server.estimation.icp import IcpParams, ReferenceModel
from server.estimation.icp_pose import refine_pose
from server.estimation.segmentation import SegmentationParams, detect_surface
from server.estimation.surface import extract_surface, noise_floor, noise_threshold
from server.geometry.pca import pca_frame
from server.geometry.transforms import invert_T, make_T
from server.services.comparison import change_map

HALF = PRESETS["half"].voxel_size_um
SHAPE = (40, 40, 400)
#: The simulator's log compression: 255 bytes over 70 dB.
BYTES_PER_DB = 255.0 / 70.0
# The noise-floor threshold under test, on synthetic bulk onsets without a surface peak (the
# threshold crossing is their depth); saturated A-scans rejected, not read off their clipped run.
PARAMS = SegmentationParams(adaptive_threshold=True, surface_depth="crossing", clipped_depth=False)


def _plane_volume(*, noise_power: float = 1.0, brightness_db: float = 0.0, seed: int = 1):
    hits = synth.plane_hits(SHAPE, HALF, depth_mm=1.0, slope=(0.05, 0.02))
    base = synth.LOOKS[synth.TISSUE]
    brighter = dataclasses.replace(base, surface_level=base.surface_level + 2.5 * brightness_db)
    saved = dict(synth.LOOKS)
    synth.LOOKS[synth.TISSUE] = brighter
    try:
        vol = synth.render(
            hits,
            SHAPE,
            HALF,
            seed=seed,
            noise_mean=35.0 + BYTES_PER_DB * 10.0 * math.log10(noise_power),
            bytes_per_db=BYTES_PER_DB,
        )
    finally:
        synth.LOOKS.clear()
        synth.LOOKS.update(saved)
    return hits, vol


# -- threshold from the noise floor -----------------------------------------------------------
def test_noise_floor_is_the_background_despite_the_signal() -> None:
    """Mode and lower spread of exponential noise in dB (mode at its mean, 0 dB; the median
    of the samples below it at -4.2 dB), measured on a volume whose lower half is tissue."""
    _, vol = _plane_volume()
    floor = noise_floor(vol.data)
    mode_byte = 35.0 + BYTES_PER_DB * 2.507  # synth's zero-mean speckle: 0 dB at +2.5
    assert abs(floor.mode - mode_byte) <= 2.0
    assert abs(floor.spread - BYTES_PER_DB * 4.22) <= 2.0


@pytest.mark.parametrize(
    ("noise_power", "brightness_db"), [(1.0, 0.0), (3.0, 0.0), (10.0, 0.0), (1.0, 6.0), (1.0, -6.0)]
)
def test_surface_stays_put_when_noise_and_brightness_change(
    noise_power: float, brightness_db: float
) -> None:
    """At 1x, 3x, 10x the noise power and ±6 dB of brightness, the detected surface stays
    within a few µm of the nominal one, in every A-scan; the fixed byte threshold breaks at
    10x (the test would catch a threshold that stopped following the floor)."""
    hits, nominal = _plane_volume(seed=1)
    ref = detect_surface(nominal.data, HALF, params=PARAMS)
    ref_offset_um = np.median(ref.depth_mm - hits.depth_mm) * 1000.0
    _, vol = _plane_volume(noise_power=noise_power, brightness_db=brightness_db, seed=2)
    got = detect_surface(vol.data, HALF, params=PARAMS)
    assert got.valid.all()
    err_um = (got.depth_mm - hits.depth_mm) * 1000.0
    # Measured: median shifts of 0.0-2.8 µm (10x: the surface is 10 dB closer to the floor,
    # its crossing moves into the PSF's rise), 95 % of the A-scans within 2.5-6.2 µm.
    assert abs(np.median(err_um) - ref_offset_um) < 3.5
    assert np.percentile(np.abs(err_um - ref_offset_um), 95) < 8.0
    fixed = extract_surface(vol.data, HALF, threshold=90, run_length=2, strong_threshold=200)
    fixed_err_um = (fixed.depth_mm - hits.depth_mm) * 1000.0
    if noise_power >= 10.0:
        assert np.mean(np.abs(fixed_err_um - ref_offset_um) > 20.0) > 0.5


# -- specular artefacts -----------------------------------------------------------------------
def test_streaks_and_saturated_peaks_give_no_point_the_rest_unchanged() -> None:
    _, vol = _plane_volume()
    clean = detect_surface(vol.data, HALF, params=PARAMS)
    assert not clean.rejected.any()
    rng = np.random.default_rng(3)
    data = vol.data.copy()
    streak = np.zeros(SHAPE[:2], bool)
    streak[rng.integers(0, SHAPE[0], 20), rng.integers(0, SHAPE[1], 20)] = True
    saturated = np.zeros(SHAPE[:2], bool)
    saturated[rng.integers(0, SHAPE[0], 20), rng.integers(0, SHAPE[1], 20)] = True
    saturated &= ~streak
    # A streak: bright over the whole depth, above the surface too (it would read k = 0).
    data[streak] = rng.integers(150, 230, size=(int(streak.sum()), SHAPE[2]))
    for i, j in np.argwhere(saturated):  # a clipped surface peak just below the onset
        k = clean.k_index[i, j]
        data[i, j, k + 1 : k + 4] = 255
    got = detect_surface(data, HALF, params=PARAMS)
    assert got.threshold == clean.threshold
    bad = streak | saturated
    assert not got.valid[bad].any()
    assert got.rejected[bad].all() and not got.rejected[~bad].any()
    np.testing.assert_array_equal(got.k_index[~bad], clean.k_index[~bad])
    np.testing.assert_array_equal(got.depth_mm[~bad], clean.depth_mm[~bad])
    # Kept, the streaks would put points at the top of the depth range.
    kept = extract_surface(data, HALF, threshold=clean.threshold or 0, run_length=2)
    assert (kept.k_index[streak] == 0).all()
    # Read off their clipped run (the default): the saturated A-scans keep a point at the
    # run's centre (k+1 .. k+3: voxel k+2.5), the streaks (no clipped run) still none.
    read = detect_surface(data, HALF, params=dataclasses.replace(PARAMS, clipped_depth=True))
    assert read.valid[saturated].all() and not read.valid[streak].any()
    dz_mm = HALF[2] / 1000.0
    np.testing.assert_allclose(
        read.depth_mm[saturated], (clean.k_index[saturated] + 2.5) * dz_mm, atol=1e-9
    )
    np.testing.assert_array_equal(read.depth_mm[~bad], clean.depth_mm[~bad])


# -- scale-aware, trimmed registration --------------------------------------------------------
_T_MESH = synth.T_OP_CLOUD @ synth._T_PS_CLOUD
_CENTRE = np.asarray(synth._BLOB.get_center())


def _shrunk(D: np.ndarray, pct: float) -> np.ndarray:
    """The blob's visible surface, shrunk by ``pct`` % about its material centre, moved by D."""
    f = 1.0 + pct / 100.0
    S = make_T(np.eye(3) * f, _CENTRE - f * _CENTRE)
    return synth.blob_cloud(D @ _T_MESH @ S @ np.linalg.inv(_T_MESH))


@pytest.fixture(scope="module")
def ref_cloud() -> np.ndarray:
    return synth.blob_cloud()


@pytest.fixture(scope="module")
def models(ref_cloud: np.ndarray) -> tuple[ReferenceModel, ReferenceModel]:
    """(scale-aware, rigid only: the oracle that shows the slide)."""
    scale_aware = ReferenceModel(ref_cloud, params=IcpParams(scale_fit=True))  # under test
    return scale_aware, ReferenceModel(ref_cloud, params=IcpParams(scale_fit=False))


def _motion(seed: int, about: np.ndarray) -> np.ndarray:
    return synth.random_motion(np.random.default_rng(seed), max_deg=2, max_mm=0.1, about=about)


def test_shrinkage_is_reported_not_slid_into_the_pose(
    models: tuple[ReferenceModel, ReferenceModel], ref_cloud: np.ndarray
) -> None:
    scaled, rigid = models
    D = _motion(1, ref_cloud.mean(axis=0))
    cur = _shrunk(D, -3.0)
    T_true = D @ scaled.T_oct_sample
    T_pca = pca_frame(cur).T_oct_sample
    T_rigid, _ = refine_pose(rigid, cur, T_pca=T_pca, T_previous=T_true)
    T, res = refine_pose(scaled, cur, T_pca=T_pca, T_previous=T_true)
    rigid_um, rigid_deg = synth.pose_errors(T_true, T_rigid)
    dt_um, dr_deg = synth.pose_errors(T_true, T)
    assert rigid_um > 40.0 and rigid_deg > 0.5  # the rigid fit locks onto one side
    # What is left: 3 % of the offset between the visible top's centroid and the material's
    # (the scale's fixed point the top view cannot see), ~12 µm here; no rotation.
    assert dt_um < 15.0 and dr_deg < 0.05, (dt_um, dr_deg)
    assert res.scale_change_pct == pytest.approx(-3.0, abs=0.1)
    e = PoseEstimator(params=PARAMS, reference=scaled).estimate_points(
        cur, previous_T_oct_sample=T_true
    )
    assert e.quality.changed and e.quality.scale_change_pct == pytest.approx(-3.0, abs=0.1)
    assert e.quality.matched_reference_fraction is not None
    assert e.quality.matched_reference_fraction > 0.95  # all of it is there, only smaller


def test_an_unchanged_sample_is_not_flagged(
    models: tuple[ReferenceModel, ReferenceModel], ref_cloud: np.ndarray
) -> None:
    scaled, _ = models
    for seed in (2, 3):
        D = _motion(seed, ref_cloud.mean(axis=0))
        cur = synth.blob_cloud(D)
        T_true = D @ scaled.T_oct_sample
        e = PoseEstimator(params=PARAMS, reference=scaled).estimate_points(
            cur, previous_T_oct_sample=T_true
        )
        dt_um, dr_deg = synth.pose_errors(T_true, e.T_oct_sample)
        assert dt_um < 1.0 and dr_deg < 0.02, (dt_um, dr_deg)
        q = e.quality
        assert not q.changed
        assert abs(q.scale_change_pct or 0.0) < 0.1
        assert abs(q.surface_offset_um or 0.0) < 1.0
        assert (q.matched_reference_fraction or 0.0) > 0.97
        assert (q.overlap_fraction or 0.0) > 0.9


def test_an_eroded_surface_is_read_as_a_lost_layer_not_as_a_tilt() -> None:
    """The fly with a 10 µm surface layer eroded (its material did not move: the truth is its
    reference's frame), in the simulator's noise-free top view: a rigid or similarity fit
    takes the thinner outline for a tilt; the normal offset beside the scale reads the layer
    and leaves the pose."""
    fly = procedural_sample("fly")
    eroded = apply_changes(fly, [{"erode": {"depth_um": 10.0}}])
    ref_cloud, cur = (
        visible_surface_points(m.mesh, T_view_mesh=invert_T(m.T_mesh_sample), pitch_mm=0.02)
        for m in (fly, eroded)
    )
    errors = {}
    for fit_offset in (True, False):
        p = IcpParams()
        p = dataclasses.replace(p, scale=dataclasses.replace(p.scale, fit_offset=fit_offset))
        ref = ReferenceModel(ref_cloud, params=p)
        e = PoseEstimator(params=PARAMS, reference=ref).estimate_points(
            cur, previous_T_oct_sample=ref.T_oct_sample
        )
        errors[fit_offset] = synth.pose_errors(ref.T_oct_sample, e.T_oct_sample)
        if fit_offset:
            assert e.quality.surface_offset_um == pytest.approx(10.0, abs=3.0)
            assert e.quality.changed  # a lost layer is a change
            assert "beneath the reference's" in (change_words(e.quality) or "")
        else:
            assert e.quality.surface_offset_um is None
    assert errors[True][0] < 6.0 and errors[True][1] < 0.1, errors
    assert errors[False][1] > 0.12, errors  # what the offset takes out (0.17° here)


def test_a_cut_sample_is_flagged_and_its_pose_stays_right(
    models: tuple[ReferenceModel, ReferenceModel], ref_cloud: np.ndarray
) -> None:
    scaled, _ = models
    D = _motion(4, ref_cloud.mean(axis=0))
    cur = synth.blob_cloud(D, cut_x_mm=0.6)
    assert len(cur) < 0.75 * len(ref_cloud)
    T_true = D @ scaled.T_oct_sample
    e = PoseEstimator(params=PARAMS, reference=scaled).estimate_points(
        cur, previous_T_oct_sample=T_true
    )
    dt_um, dr_deg = synth.pose_errors(T_true, e.T_oct_sample)
    assert dt_um < 2.0 and dr_deg < 0.02, (dt_um, dr_deg)
    q = e.quality
    assert q.changed and q.matched_reference_fraction is not None
    assert 0.6 < q.matched_reference_fraction < 0.8
    assert abs(q.scale_change_pct or 0.0) < 0.3


def test_change_map_shows_what_changed_after_the_fit(
    models: tuple[ReferenceModel, ReferenceModel], ref_cloud: np.ndarray
) -> None:
    """A 60 µm bump on a shrunk, moved sample: after the final (similarity) fit the change
    map is ~0 everywhere but at the bump, which it shows at its height."""
    scaled, _ = models
    D = _motion(5, ref_cloud.mean(axis=0))
    cur = _shrunk(D, -2.0)
    c = cur.mean(axis=0)
    bump = np.linalg.norm(cur[:, :2] - c[:2], axis=1) < 0.25
    assert bump.sum() > 100
    cur = cur.copy()
    cur[bump, 2] -= 0.06  # towards the scanner
    e = PoseEstimator(params=PARAMS, reference=scaled).estimate_points(
        cur, previous_T_oct_sample=D @ scaled.T_oct_sample
    )
    cmp = change_map(e, scaled)
    d_um = cmp.distances_mm * 1000.0
    # Unchanged: under the comparison's 20 µm (nearest grid point of a 20 µm grid, ~9 µm).
    assert np.median(d_um[~bump]) < 12.0
    assert np.median(d_um[bump]) > 40.0
    assert e.T_fit_ref_cur is not None and e.quality.scale_change_pct is not None
    assert e.quality.scale_change_pct == pytest.approx(-2.0, abs=0.15)


def test_iteration_records_carry_the_registration_into_the_trace() -> None:
    """The loop copies the estimate's registration figures into its record; the trace row
    keeps what is not a column in ``extra``."""
    from server.estimation.estimator import PoseQuality
    from server.servo.loop import IterationRecord
    from server.store.jobs import trace_values

    names = {f.name for f in dataclasses.fields(IterationRecord)}
    figures = {
        "icp_fitness",
        "icp_rmse_mm",
        "overlap_fraction",
        "scale_change_pct",
        "surface_offset_um",
        "matched_reference_fraction",
        "changed",
    }
    assert figures <= names
    assert figures <= {f.name for f in dataclasses.fields(PoseQuality)}
    z = np.zeros(3)
    record = IterationRecord(
        iteration=0,
        time_s=0.0,
        rig_time_s=0.0,
        T_oct_sample=np.eye(4),
        error=np.zeros(6),
        v_c=np.zeros(6),
        sample_twist=np.zeros(6),
        move_translation_mm=z,
        move_rotation_deg=z,
        step_scale=1.0,
        robot_q=np.zeros(6),
        n_points=100,
        touches_fov_border=False,
        timings_s={},
        icp_fitness=0.97,
        icp_rmse_mm=0.004,
        overlap_fraction=0.9,
        scale_change_pct=-3.0,
        surface_offset_um=9.5,
        matched_reference_fraction=0.8,
        changed=True,
    )
    extra = trace_values(1, record)["extra"]
    assert extra["scale_change_pct"] == -3.0 and extra["changed"] is True
    assert extra["surface_offset_um"] == 9.5
    assert extra["matched_reference_fraction"] == 0.8 and extra["overlap_fraction"] == 0.9


def test_threshold_keeps_still_within_a_series_and_follows_a_real_floor_change() -> None:
    """Two scans of the same session keep the first threshold (a floor read off one volume
    jitters; a jittering threshold shakes the onset, scan to scan); a 10x floor moves it."""
    _, a = _plane_volume(seed=1)
    _, b = _plane_volume(seed=2)
    _, loud = _plane_volume(noise_power=10.0, seed=3)
    t_a = detect_surface(a.data, HALF, params=PARAMS).threshold
    assert t_a is not None
    t_b = detect_surface(b.data, HALF, params=PARAMS, previous_threshold=t_a).threshold
    assert t_b == t_a
    t_loud = detect_surface(loud.data, HALF, params=PARAMS, previous_threshold=t_a).threshold
    assert t_loud is not None and t_loud > t_a + 20


@pytest.mark.parametrize("preset", ["quarter", "half"])
def test_the_floor_of_a_still_sample_reads_the_same_threshold_scan_to_scan(preset: str) -> None:
    """A small volume's floor is read off as many samples as a full one's, so that the
    threshold's jitter over scans of a still sample stays within the hysteresis that holds
    it for a run: 512 A-scans of the quarter preset's 256 samples moved it by 5 bytes (and
    the surface's onset with it; an ideal trial's end took 70 scans instead of ~50)."""
    rig = SimulatedRig(preset=preset, sample="fly", seed=0)
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    thresholds = [
        noise_threshold(rig.scanner.acquire().data, k=PARAMS.noise_threshold_k)[0] for _ in range(8)
    ]
    assert max(thresholds) - min(thresholds) < PARAMS.threshold_hysteresis, thresholds


def test_a_first_estimate_of_a_cut_fly_is_found_by_global_registration() -> None:
    """The fly put back with 20 % cut off its abdomen's end (``--trials changed`` test 6), a
    first estimate (no previous one): its PCA frame comes out ~160° and ~0.6 mm off, which
    no sign flip and no coarse scale corrects (fitness 0.58 without the fallback); the
    global start (FPFH + RANSAC) finds it."""
    from server.bench.demo import Trial
    from server.data import changed_trials
    from server.devices.sim.rig import CalibrationError, SimulatedRig
    from server.devices.sim.samples import procedural_sample
    from server.estimation.estimator import make_reference
    from server.geometry.transforms import pose_error
    from server.servo.loop import platform_plane_hint

    trial = Trial.model_validate(next(t for t in changed_trials() if t["test"] == 6))
    rig = SimulatedRig(
        preset="half",
        sample=procedural_sample("fly"),
        seed=6000,
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
    )
    rig.place_sample_at_pose(trial.reference())
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    ref_volume, T_ref_true = rig.scanner.acquire(), rig.true_T_oct_sample()
    rig.place_sample_at_pose(trial.reference(), change=trial.change)  # true error: 0
    volume = rig.scanner.acquire()
    for min_fitness, found in ((0.8, True), (0.0, False)):
        model = make_reference(
            ref_volume,
            params=SegmentationParams(),
            platform_plane_hint=hint,
            icp_params=IcpParams(min_init_fitness=min_fitness),
        )
        e = PoseEstimator(params=SegmentationParams(), reference=model).estimate(
            volume, platform_plane_hint=hint
        )
        err = pose_error(T_ref_true, rig.true_T_oct_sample()) - pose_error(
            model.T_oct_sample, e.T_oct_sample
        )
        dt_um, dr_deg = 1000.0 * np.linalg.norm(err[:3]), np.linalg.norm(err[3:])
        if found:
            assert e.icp_init == "global", e.icp_init
            assert dt_um < 5.0 and dr_deg < 0.05, (dt_um, dr_deg)
            assert e.quality.changed  # and it says the sample lost a part
        else:
            assert dr_deg > 10.0, (dt_um, dr_deg)
