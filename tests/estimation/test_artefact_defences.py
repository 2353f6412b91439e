"""The pipeline a real rig needs (issue 21, points 2 and 4): a fixed line subtracted, a cover
looked beneath with its refraction corrected, a glass dish taken as the platform, a mirror
image above zero delay rejected, in-scan motion corrected (or a rescan asked for), and each
estimate's uncertainty, calibrated against the truth; what was found named in words.

The artefacts are injected into the simulator's own volumes (``tests/kits/artefact_inject.py``)
at ``rig`` realism, half preset: the fly at the paper's first trial's pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from kits import artefact_inject as ai

from server.devices.interfaces import Volume
from server.devices.presets import PRESETS
from server.devices.sim.rig import SimulatedRig
from server.estimation import pipeline
from server.estimation.artefacts import ArtefactReport, Interface, ScanMotion
from server.estimation.estimator import PoseEstimate, PoseEstimator, make_reference
from server.estimation.segmentation import SegmentationParams
from server.estimation.verify import scan_problem
from server.geometry.transforms import invert_T, pose_error
from server.servo.ending import with_artefacts
from server.servo.loop import platform_plane_hint
from server.servo.params import JobState

POSE = [4.0, 4.5, 1.0, 5.0, -3.0, 10.0]
PARAMS = SegmentationParams()
#: pca+icp's tolerance under the paper's strategy: a defence leaves the pose within it.
TOL_MM, TOL_DEG = 0.002, 0.02


@dataclasses.dataclass
class Scene:
    rig: SimulatedRig
    hint: tuple
    reference: object
    clean: Volume
    clean_estimate: PoseEstimate


@pytest.fixture(scope="module")
def scene() -> Scene:
    rig = SimulatedRig(preset="half", sample="fly", seed=0, realism="rig")
    rig.place_sample_at_pose(POSE)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = make_reference(rig.scanner.acquire(), params=PARAMS, platform_plane_hint=hint)
    clean = rig.scanner.acquire()
    est = _estimator(reference).estimate(clean, platform_plane_hint=hint)
    assert est.quality.matched
    return Scene(rig, hint, reference, clean, est)


def _estimator(reference: object, params: SegmentationParams = PARAMS) -> PoseEstimator:
    return PoseEstimator(method="pca+icp", params=params, reference=reference)  # type: ignore[arg-type]


def _estimate(scene: Scene, volume: Volume, hint: tuple | None = None) -> PoseEstimate:
    hint = scene.hint if hint is None else hint
    return _estimator(scene.reference).estimate(volume, platform_plane_hint=hint)


def _off(a: PoseEstimate, b: PoseEstimate) -> tuple[float, float]:
    """(mm, deg) between two estimates."""
    assert np.all(np.isfinite(a.T_oct_sample)) and np.all(np.isfinite(b.T_oct_sample))
    e = pose_error(a.T_oct_sample, b.T_oct_sample)
    return float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def test_a_clean_volume_shows_no_artefact(scene: Scene) -> None:
    """The defences find nothing in clean volumes (the fly, the ant, the branch): no line, no
    interface, no fold, no motion corrected."""
    assert scene.clean_estimate.artefacts is not None
    assert not scene.clean_estimate.artefacts.found, scene.clean_estimate.artefacts
    for sample in ("ant", "branch"):
        rig = SimulatedRig(preset="half", sample=sample, seed=1, realism="rig")
        rig.place_sample_at_pose([4.0, 4.5, 1.0, 2.0, -3.0, 20.0])
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        ref = make_reference(rig.scanner.acquire(), params=PARAMS, platform_plane_hint=hint)
        est = _estimator(ref).estimate(rig.scanner.acquire(), platform_plane_hint=hint)
        assert est.artefacts is not None and not est.artefacts.found, (sample, est.artefacts)


def test_a_fixed_line_at_0_2_mm_is_subtracted_not_taken_for_the_surface(scene: Scene) -> None:
    """+12 dB at 0.2 mm in every A-scan made the whole field "surface" (the estimate 4 mm /
    100° off, ICP matching nothing): subtracted, the estimate is the clean one's."""
    got = _estimate(scene, ai.fixed_line(0.2, db=12.0)(scene.clean))
    assert got.quality.matched, got.quality
    t_mm, r_deg = _off(scene.clean_estimate, got)
    assert t_mm < 0.2 * TOL_MM and r_deg < 0.2 * TOL_DEG, (t_mm, r_deg)
    assert got.artefacts is not None and len(got.artefacts.lines) == 1
    depth_mm, db = got.artefacts.lines[0]
    assert abs(depth_mm - 0.2) < 0.01 and 10.0 < db < 14.0, got.artefacts.lines
    words = got.artefacts.words()
    assert words is not None and "fixed line" in words and "0.20 mm" in words


@pytest.mark.parametrize("kind", ["coverslip", "liquid"])
def test_a_cover_over_the_sample_is_looked_beneath_and_its_refraction_corrected(
    scene: Scene, kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A coverslip (two glass faces) or a liquid surface over the fly, tilted by 1°: the fly is
    found beneath it, its depths corrected for the refraction ((n - 1)·t = 88 µm beneath the
    coverslip; 1.33 x the depth beneath the water), the pose within the tolerance of the clean
    one's; the interface reported (kind, depth, tilt). Both without the table's motion read
    off the plate (``plate_motion``): beneath the water the plate lies beyond the depth range,
    and the clean volume's correction alone moved the clean pose by 0.047°."""
    monkeypatch.setattr(pipeline, "PLATE_MOTION", False)
    clean = _estimate(scene, scene.clean)
    dz_mm = PRESETS["half"].voxel_size_um[2] / 1000.0
    # The coverslip's shift a whole number of samples (13): the injection then moves the
    # bytes exactly (a fractional shift by interpolation moved the fly's peaks unevenly).
    thickness_mm = 13 * dz_mm / (ai.N_GLASS - 1.0)
    volume = ai.cover(kind, depth_mm=0.3, tilt_deg=1.0, thickness_mm=thickness_mm)(scene.clean)  # type: ignore[arg-type]
    got = _estimate(scene, volume)
    assert got.quality.matched, got.quality
    t_mm, r_deg = _off(clean, got)
    assert t_mm < TOL_MM and r_deg < TOL_DEG, (t_mm, r_deg, got.artefacts)
    assert got.artefacts is not None and len(got.artefacts.interfaces) == 1
    face = got.artefacts.interfaces[0]
    assert face.kind == kind and face.corrected, face
    assert abs(face.depth_mm - 0.3) < 0.01 and abs(face.tilt_deg - 1.0) < 0.1, face
    if kind == "coverslip":
        assert face.thickness_mm == pytest.approx(thickness_mm, abs=0.005)
    words = got.artefacts.words()
    assert words is not None and "a bright plane spanning the field at 0.30 mm" in words


def test_a_glass_dish_under_the_sample_is_taken_as_the_platform(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A glass floor 1 mm above the platform's predicted plane (beyond the plane search's
    reach): the platform the segmentation removes, not the sample. Both without the table's
    motion read off the plate (``plate_motion``): the injected floor does not move with the
    B-scans, and the clean volume's correction alone moved the clean pose by 0.045°."""
    monkeypatch.setattr(pipeline, "PLATE_MOTION", False)
    clean = _estimate(scene, scene.clean)
    got = _estimate(scene, ai.dish(depth_mm=2.0)(scene.clean))
    assert got.quality.matched, got.quality
    t_mm, r_deg = _off(clean, got)
    assert t_mm < TOL_MM and r_deg < TOL_DEG, (t_mm, r_deg)
    assert got.artefacts is not None
    assert [i.kind for i in got.artefacts.interfaces] == ["dish"], got.artefacts


def test_a_mirror_image_above_zero_delay_is_not_taken_as_surface(scene: Scene) -> None:
    """The fly raised 1 mm, three quarters of it above zero delay: that part folds back
    mirrored about the top of the range. Without the defences two thirds of the cloud lie on
    the mirror image; with them no point does (the fold and the returns near the top around
    it rejected: what is left of the fly below zero delay is too little to keep), the
    estimate counts as cut off at the top and the words say why. (A shallower fold, its
    mirrored surface within ~80 µm of the top, is not told from a surface there: measured at
    0.95 and 0.97 mm, 51-64 % of the cloud on the mirror, flagged cut off at the top.)"""
    raise_mm = 1.0
    volume = ai.folded(raise_mm=raise_mm)(scene.clean)
    hint = (np.asarray(scene.hint[0], dtype=float) - [0.0, 0.0, raise_mm], scene.hint[1])
    true_depth = scene.rig.scanner._last_hits.depth_mm - raise_mm  # the raised surface
    pitch = np.asarray(volume.voxel_size_um[:2]) / 1000.0

    def on_mirror(estimate: PoseEstimate) -> float:
        ij = np.floor(estimate.points_mm[:, :2] / pitch).astype(int)
        off_um = np.abs(estimate.points_mm[:, 2] - true_depth[ij[:, 0], ij[:, 1]]) * 1000.0
        return float(np.mean(off_um > 20.0)) if len(off_um) else 0.0

    raw = _estimator(scene.reference, dataclasses.replace(PARAMS, artefact_defences=False))
    assert on_mirror(raw.estimate(volume, platform_plane_hint=hint)) > 0.5
    got = _estimate(scene, volume, hint=hint)
    assert on_mirror(got) == 0.0
    assert got.quality.touches_fov_border
    assert got.artefacts is not None and got.artefacts.mirror_share > 0.02
    assert "mirror image" in (got.artefacts.words() or "")


def test_in_scan_motion_is_measured_and_corrected_per_b_scan(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """3 µm of vibration at 10 Hz during the 2.4 s C-scan (the issue's 0.14-0.19° of static
    error): measured (~2.1 µm rms), corrected per B-scan, the rotation at most 0.6x as far
    from the still scan's as without the correction (measured 0.035° against 0.08° before the
    simulator moved within a scan; with its default 0.3 µm rms of vibration, half of it
    lateral, in the still scan too: 0.052° against 0.095°; the offsets read with a gain of
    0.94 and 0.2 µm rms of error) and the translation within 5 µm. Read against the
    reference (``motion_fit``) with the plate's reading off; with it on (``plate_motion``:
    the whole B-scan moves, its plate too), as close or closer."""
    offsets = ai.vibration_offsets_um(scene.clean.shape[1], amplitude_um=3.0, hz=10.0)
    volume = ai.in_scan_motion(offsets)(scene.clean)
    plate = _estimate(scene, volume)
    monkeypatch.setattr(pipeline, "PLATE_MOTION", False)
    clean = _estimate(scene, scene.clean)
    got = _estimate(scene, volume)
    m = got.artefacts.motion if got.artefacts is not None else None
    assert m is not None and m.corrected and not m.rescan, m
    assert 1.4 < m.rms_um < 2.8, m
    raw = _estimator(scene.reference, dataclasses.replace(PARAMS, artefact_defences=False))
    uncorrected = raw.estimate(volume, platform_plane_hint=scene.hint)
    t_mm, r_deg = _off(clean, got)
    _, r0_deg = _off(clean, uncorrected)
    assert t_mm < 0.005, t_mm
    assert r_deg < 0.6 * r0_deg, (r_deg, r0_deg)
    tp_mm, rp_deg = _off(scene.clean_estimate, plate)
    assert tp_mm < 0.005 and rp_deg <= max(r_deg, 0.02), (tp_mm, rp_deg, r_deg)
    assert "the sample moved during the scan" in (got.artefacts.words() or "")  # type: ignore[union-attr]


def test_a_knock_during_the_scan_asks_for_a_rescan(scene: Scene) -> None:
    """A 40 µm jump halfway through the scan: beyond a per-B-scan correction, the scan is
    taken again (a failed scan's words) rather than used."""
    ny = scene.clean.shape[1]
    offsets = np.where(np.arange(ny) >= ny // 2, 40.0, 0.0)
    got = _estimate(scene, ai.in_scan_motion(offsets)(scene.clean))
    assert got.artefacts is not None and got.artefacts.rescan, got.artefacts.motion
    words = scan_problem(got.quality, got.points_mm, grid=PRESETS["half"], artefacts=got.artefacts)
    assert words is not None and "taken again" in words and "moved during the scan" in words


def test_each_estimate_carries_a_calibrated_uncertainty(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """pca+icp: a per-axis std (mm, deg) on every estimate; over 8 scans of the still fly its
    scatter against the truth (which the estimate does not see) lies within a factor of 2 of
    the std the estimates carry (translation and rotation norms). Calibrated (``INFLATION``,
    ``VIBRATION_FLOOR_MM``) with the table's vibration in every scan: with it read off the
    plate (``plate_motion``) the scatter is 0.14x (translation) and 0.46x (rotation) the std
    carried, conservative, not yet recalibrated; here without it (a reference of its own)."""
    monkeypatch.setattr(pipeline, "PLATE_MOTION", False)
    rig = scene.rig
    ref = make_reference(rig.scanner.acquire(), params=PARAMS, platform_plane_hint=scene.hint)
    est = _estimator(ref)
    T_ref_true = rig.true_T_oct_sample()
    errors, stds = [], []
    for _ in range(8):
        got = est.estimate(rig.scanner.acquire(), platform_plane_hint=scene.hint)
        assert got.quality.pose_std is not None and got.quality.pose_std.shape == (6,)
        goal = rig.true_T_oct_sample() @ invert_T(T_ref_true) @ ref.T_oct_sample  # type: ignore[attr-defined]
        errors.append(pose_error(goal, got.T_oct_sample))
        stds.append(got.quality.pose_std)
    actual = np.std(np.array(errors), axis=0, ddof=1)
    predicted = np.sqrt(np.mean(np.array(stds) ** 2, axis=0))
    for part in (slice(0, 3), slice(3, 6)):
        ratio = np.linalg.norm(actual[part]) / np.linalg.norm(predicted[part])
        assert 0.5 <= ratio <= 2.0, (part, actual, predicted)
    pca = PoseEstimator(method="pca", params=PARAMS, reference=ref)  # type: ignore[arg-type]
    assert pca.estimate(scene.clean, platform_plane_hint=scene.hint).quality.pose_std is None


def test_a_job_that_ends_on_an_artefact_names_it_with_a_remedy() -> None:
    """Point 4: a failed job's reason says what its last scan showed, with the remedy; once."""
    report = ArtefactReport(
        interfaces=(
            Interface("coverslip", 1.5, 1.0, 0.99, refractive_index=1.52, thickness_mm=0.17),
        ),
        motion=ScanMotion(rms_um=2.0, max_jump_um=7.5, corrected=True, rescan=False),
    )
    estimate = PoseEstimate(
        T_oct_sample=np.eye(4),
        quality=None,  # type: ignore[arg-type]
        points_mm=np.zeros((0, 3)),
        method="pca+icp",
        timings_s={},
        artefacts=report,
    )
    reason = with_artefacts(JobState.FAILED, "stalled", estimate)
    assert reason.startswith("stalled; the last scan showed a bright plane spanning the field")
    assert "at 1.50 mm" in reason and "coverslip" in reason and "remove it" in reason
    assert "surface jumps of up to 7.5 µm between B-scans" in reason
    assert "check the table's isolation" in reason
    assert with_artefacts(JobState.FAILED, reason, estimate) == reason
    assert with_artefacts(JobState.CONVERGED, "converged", estimate) == "converged"


def test_the_simulators_own_artefacts_are_dealt_with() -> None:
    """The simulator's artefacts (``SimulatedRig.set_artefacts``), not injected ones: a fixed
    line of +12 dB at 0.2 mm, a coverslip and a liquid surface over the fly (2.3 mm above the
    platform, tilted 1° on it). Without the defences the covers give no pose and the line
    (+12 dB with the noise, as the simulator counts it: weaker than a line added over it)
    costs the cloud 15 % of its points; with them each is found and named, the estimate
    matches its reference, and the line's cloud is the clean one's size. (Under the coverslip
    and the water their faces, facing the beam, saturate and streak about half the field's
    A-scans: half the fly is lost there, the pose off by up to ~6 µm / 0.1° at half.)"""
    rig = SimulatedRig(preset="half", sample="fly", seed=0, realism="rig")
    rig.place_sample_at_pose(POSE)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    ref = make_reference(rig.scanner.acquire(), params=PARAMS, platform_plane_hint=hint)
    raw = _estimator(ref, dataclasses.replace(PARAMS, artefact_defences=False))
    n_clean = _estimator(ref).estimate(rig.scanner.acquire(), platform_plane_hint=hint).quality
    for spec, want in (
        ({"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}]}, "fixed line"),
        ({"cover": {"kind": "coverslip", "z_mm": 2.3, "tilt_deg": 1.0}}, "coverslip"),
        ({"cover": {"kind": "liquid", "z_mm": 2.3, "tilt_deg": 1.0}}, "liquid surface"),
    ):
        rig.set_artefacts(spec)
        volume = rig.scanner.acquire()
        fooled = raw.estimate(volume, platform_plane_hint=hint).quality
        got = _estimator(ref).estimate(volume, platform_plane_hint=hint)
        if "cover" in spec:
            assert not fooled.matched, spec
        else:
            assert fooled.n_points < 0.9 * n_clean.n_points, (fooled.n_points, n_clean.n_points)
            assert got.quality.n_points > 0.95 * n_clean.n_points, got.quality.n_points
        assert got.quality.matched and got.quality.match_share >= 0.9, (spec, got.quality)
        assert got.artefacts is not None and want in (got.artefacts.words() or ""), got.artefacts
        if "cover" in spec:
            (face,) = got.artefacts.interfaces
            assert abs(face.depth_mm - 0.7) < 0.05 and face.corrected, face
