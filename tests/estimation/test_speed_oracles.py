"""The pipeline's fast paths of issue 27 against their plain oracles, on the simulator's own
volumes at ``rig`` realism (a clean scan, a coverslip no face of which shows, the faint
glass dish the hexapod tilted, fixed lines): the RANSAC plane's counts by the numba kernel
(``interfaces.dominant_plane``), the mean A-scan above the plate summed where it lies
(``glass_floor.profile_above``), the A-scans about a plane in one pass
(``interfaces.near_plane``), the plate's per-B-scan sums by weights instead of masked
copies (``plate_motion.read_plate_motion``), the deformation's residual map queried on the coarse
cloud's cell grid instead of its KD-tree (``deformation.with_deformation``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.bench.trials import load_trials, trial_sample
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation import glass_floor, interfaces, pipeline, plate_motion
from server.estimation.background import db_per_count
from server.estimation.deformation import surface_deformation_um
from server.estimation.platform_shift import _band, _plate
from server.estimation.reference import make_reference
from server.estimation.segmentation import SegmentationParams
from server.servo.observe import acquire

#: Where the hexapod ended the artefacts set's test 6 (the branch on a dish) at the full grid.
DISH_END_Q = [0.908, 0.741, 0.134, -8.518, 13.448, -6.27]

SCENES: dict[str, tuple[int, dict[str, Any] | None, list[float] | None]] = {
    "clean ant": (5, None, None),
    "unseen coverslip": (5, {"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 5.0}}, None),
    "faint dish": (6, {"cover": {"kind": "dish"}}, DISH_END_Q),
    "fixed lines": (3, {"fixed_lines": [{"depth_mm": 0.5, "db": 9.0}]}, None),
    "tilted liquid": (7, {"cover": {"kind": "liquid", "z_mm": 2.0, "tilt_deg": 0.5}}, None),
}


def _volume_and_args(name: str, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """The scene's volume at the half grid through ``segment_volume``, with the arguments it
    handed ``platform_offset_um`` (the surface, the segmented platform)."""
    test, artefacts, q = SCENES[name]
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == test)
    rig = SimulatedRig(
        preset="half",
        sample=trial_sample(trial.samples()[0], None),
        seed=1000 * test,
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
    )
    if artefacts is not None:
        rig.set_artefacts(artefacts)
    rig.place_sample_at_pose(trial.reference())
    if q is not None:
        rig.hexapod.move_absolute(q)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    seen: dict[str, Any] = {}
    original = pipeline.platform_offset_um

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.update(surface=args[0], platform=args[1], data=kwargs["data"])
        return original(*args, **kwargs)

    monkeypatch.setattr(pipeline, "platform_offset_um", spy)
    params = SegmentationParams()
    pipeline.segment_volume(scan.volume, params, scan.hint)
    seen["volume"] = scan.volume
    return seen


@pytest.mark.parametrize("name", sorted(SCENES))
def test_fast_paths_give_the_plain_answers(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    seen = _volume_and_args(name, monkeypatch)
    surface = seen["surface"]
    idx = np.flatnonzero(surface.valid)
    assert len(idx) > 1000
    # The RANSAC plane: the same hypothesis wins, the same inliers fitted.
    for seed in range(12):
        rng = np.random.default_rng(seed)
        pick = idx[rng.choice(len(idx), size=min(500 + 700 * seed, len(idx)), replace=False)]
        P = interfaces.points_at(surface, pick)
        plain = interfaces.dominant_plane(P, np.random.default_rng(seed), hypotheses=48, plain=True)
        fast = interfaces.dominant_plane(P, np.random.default_rng(seed), hypotheses=48)
        assert plain is not None and fast is not None
        np.testing.assert_allclose(fast.normal, plain.normal, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(fast.point_mm, plain.point_mm, rtol=0.0, atol=1e-12)
    # The A-scans about a plane: the kernel's one pass, the depth map's mask's indices.
    planes = [interfaces.dominant_plane(P, np.random.default_rng(0), hypotheses=48)]
    planes.append(seen["platform"])
    for plane in (p for p in planes if p is not None):
        for half_mm in (0.0005, interfaces.TOLERANCE_MM, 0.9):
            fast_idx = interfaces.near_plane(surface, plane, half_mm)
            plain_idx = interfaces.near_plane(surface, plane, half_mm, plain=True)
            assert np.array_equal(fast_idx, plain_idx), (plane, half_mm)
    # The mean A-scan above the plate, to the bit (the faint dish's +4 dB peak is read in it).
    if seen["platform"] is not None:
        # Under a level liquid the delay beneath varies across a tilted plate, which may then
        # not be found about the segmented platform: the profile's oracle runs on the latter.
        plate = _plate(_band(surface, seen["platform"])) or seen["platform"]
        data = seen["data"]
        plain_profile = glass_floor.profile_above(data, surface, plate, plain=True)
        fast_profile = glass_floor.profile_above(data, surface, plate)
        assert (plain_profile is None) == (fast_profile is None)
        if plain_profile is not None and fast_profile is not None:
            assert np.array_equal(plain_profile, fast_profile)
        else:
            assert name == "tilted liquid"  # the others show the plate and what lies above it
        volume = seen["volume"]
        db_count = db_per_count(volume.metadata, volume.data.dtype)
        glass = glass_floor.glass_above(data, surface, plate, db_count=db_count)
        assert (glass is not None) == (name == "faint dish"), glass  # what the profile tells
        # The table's motion read off the plate: the per-B-scan sums to the bit, the plate's
        # refit by sums in another order than BLAS's (float rounding: 1e-12 mm is 1e-9 µm).
        fast_motion = plate_motion.read_plate_motion(surface, seen["platform"])
        plain_motion = plate_motion.read_plate_motion(surface, seen["platform"], plain=True)
        assert (fast_motion is None) == (plain_motion is None)
        if fast_motion is not None and plain_motion is not None:
            np.testing.assert_allclose(fast_motion.offsets_mm, plain_motion.offsets_mm, atol=1e-12)
            np.testing.assert_allclose(fast_motion.sigma_mm, plain_motion.sigma_mm, atol=1e-12)
            assert fast_motion.covered == plain_motion.covered
        r = np.random.default_rng(0).normal(0.0, 0.002, 20_000)
        j = np.random.default_rng(1).integers(0, 300, len(r))
        fast_sums = plate_motion._per_bscan(r, j, 300, plain=False)
        plain_sums = plate_motion._per_bscan(r, j, 300, plain=True)
        assert all(np.array_equal(a, b) for a, b in zip(fast_sums, plain_sums, strict=True))


def test_the_deformation_reads_the_same_on_the_cell_grid() -> None:
    """The residual map's nearest reference points by the coarse cloud's cell grid (what
    ``with_deformation`` queries now) and by its KD-tree (before): the same reading, on the
    reference's own points moved by a smooth bump (a deformation) and by noise."""
    rig = SimulatedRig(preset="half", sample="fly", seed=3, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    reference = make_reference(
        scan.volume, params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    ref = reference.cloud_coarse
    Q, N = np.asarray(ref.points), np.asarray(ref.normals)
    rng = np.random.default_rng(0)
    X = np.asarray(reference.cloud.points)
    c = X.mean(axis=0)
    for bump_mm in (0.0, 0.004, 0.012):
        Y = X.copy()
        Y[:, 2] += bump_mm * np.exp(-((X[:, :2] - c[:2]) ** 2).sum(axis=1) / 0.5)
        Y += rng.normal(0.0, 0.002, Y.shape)
        by_tree = surface_deformation_um(Y, Q, N, reference.kdtree)
        by_cells = surface_deformation_um(Y, Q, N, reference.coarse_index)
        assert by_tree is not None and by_cells is not None
        assert by_cells == pytest.approx(by_tree, abs=1e-9), (bump_mm, by_tree, by_cells)
