"""The table's axial motion read off a cover's face where the plate is not seen (issue 21;
``server/estimation/cover_motion.py``): under a liquid the plate lies beyond the range, and
the ant's weakly held roll took each scan's vibration (test 14 of the artefacts set: 0.04 and
0.20° off in two runs)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from server.bench.demo import load_trials, trial_rig
from server.devices.presets import PRESETS
from server.estimation import interfaces
from server.estimation.artefacts import ArtefactReport, Interface, InterfaceKind
from server.estimation.cover_motion import read_cover_motion, shifted_by_cover
from server.estimation.pipeline import segment_volume
from server.estimation.segmentation import Segmentation, SegmentationParams
from server.estimation.surface import SurfaceMap
from server.servo.loop import platform_plane_hint

PITCH_UM = (20.0, 20.0, 3.46)
NX, NY = 200, 225
FACE_MM = 1.0


def _motion_um() -> npt.NDArray[np.float64]:
    """(ny,) 1 µm rms at 10 Hz over B-scans 5.3 ms apart, less its linear part."""
    t = np.arange(NY) * 5.3e-3
    z = math.sqrt(2.0) * np.sin(2 * math.pi * 10.0 * t + 0.4)
    A = np.column_stack([np.ones(NY), np.arange(NY)])
    return z - A @ np.linalg.lstsq(A, z, rcond=None)[0]


def _faced(motion_um: npt.NDArray[np.float64]) -> SurfaceMap:
    """A liquid's face 1 mm down, tilted 0.3° along x, 0.3 µm of depth noise, each B-scan
    moved by its motion; a third of the field clipped (its run's centre read 1.5 µm
    shallower than an unclipped face's vertex) and a few A-scans lost to a glint."""
    rng = np.random.default_rng(5)
    x = (np.arange(NX) + 0.5) * PITCH_UM[0] / 1000.0
    X = np.broadcast_to(x[:, None], (NX, NY))
    depth = FACE_MM + math.tan(math.radians(0.3)) * (X - 2.0)
    depth = depth + rng.normal(0.0, 0.3e-3, depth.shape) + motion_um[None, :] / 1000.0
    clipped = X < 4.0 / 3.0
    depth[clipped] -= 1.5e-3
    lost = rng.random(depth.shape) < 0.02
    depth[lost] = np.nan
    k = np.where(lost, -1, np.round(np.nan_to_num(depth) / (PITCH_UM[2] / 1000.0))).astype(np.int32)
    return SurfaceMap(
        depth_mm=depth,
        intensity=np.where(clipped, 255, 180).astype(np.uint16),
        k_index=k,
        voxel_size_um=PITCH_UM,
        n_depth=1024,
    )


def _report(kind: InterfaceKind = "liquid") -> ArtefactReport:
    face = Interface(kind=kind, depth_mm=FACE_MM, tilt_deg=0.3, share=0.98, corrected=True)
    return ArtefactReport(
        lines=(), masked_um=0.0, interfaces=(face,), mirror_share=0.0, motion=None
    )


def test_a_liquid_face_reads_each_bscans_motion_through_its_clipped_part() -> None:
    truth = _motion_um()
    read = read_cover_motion(_faced(truth), _report())
    assert read is not None and read.kind == "liquid"
    assert read.motion.covered > 0.95
    err_um = read.motion.offsets_mm * 1000.0 - truth
    assert float(np.sqrt(np.mean(err_um**2))) < 0.05
    assert read.beneath_scale == pytest.approx(1.0 / interfaces.N_WATER)


def test_no_cover_no_reading() -> None:
    faced = _faced(_motion_um())
    assert read_cover_motion(faced, None) is None
    assert read_cover_motion(None, _report()) is None
    assert read_cover_motion(faced, _report("dish")) is None  # a floor: the plate's reading
    none = ArtefactReport(lines=(), masked_um=0.0, interfaces=(), mirror_share=0.0, motion=None)
    assert read_cover_motion(faced, none) is None


def test_beneath_a_liquid_a_bscans_offset_over_n_is_taken_off() -> None:
    """The refraction correction scales depths beneath the face by 1/n about its fixed
    plane: a point the whole view's motion d moved is left d/n deeper there, d above it."""
    truth = _motion_um()
    read = read_cover_motion(_faced(truth), _report())
    assert read is not None
    depth = np.full((NX, NY), FACE_MM + 0.5)  # beneath the face (corrected)
    depth[:10] = FACE_MM - 0.1  # above it (a sample breaking through)
    surface = SurfaceMap(
        depth_mm=depth,
        intensity=np.full((NX, NY), 100, np.uint16),
        k_index=np.ones((NX, NY), np.int32),
        voxel_size_um=PITCH_UM,
        n_depth=1024,
    )
    ij = np.argwhere(np.ones((NX, NY), bool))
    x, y = surface.xy_mm()
    pts = np.column_stack([x[ij[:, 0]], y[ij[:, 1]], depth[ij[:, 0], ij[:, 1]]])
    seg = Segmentation(
        mask=np.ones((NX, NY), bool),
        points_mm=pts,
        ij=ij,
        platform=None,
        touches_fov_border=False,
        n_components=1,
        timings_s={},
    )
    moved, seg2 = shifted_by_cover(seg, surface, read)
    off = read.motion.offsets_mm
    np.testing.assert_allclose(moved.depth_mm[50], depth[50] - off / interfaces.N_WATER)
    np.testing.assert_allclose(moved.depth_mm[5], depth[5] - off)
    np.testing.assert_allclose(seg2.points_mm[:, 2], moved.depth_mm[ij[:, 0], ij[:, 1]])


def test_a_shaken_scan_under_a_liquid_lies_where_a_still_one_does() -> None:
    """Test 14's ant under 2 mm of liquid at its reference pose (half grid: 20 B-scans cross
    it, a tenth of a second), scanned still and under 2 µm rms of axial vibration at 10 Hz:
    B-scan by B-scan, the shaken cloud's median depth (less a tilt's linear part) lies where
    the still one's does: 0.06 µm rms apart; 0.57 µm without the face's reading (the
    refraction's correction leaves d / n of the motion d beneath the face)."""
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == 14)
    rig = trial_rig(trial, preset="half", realism="rig").rig
    rig.place_sample_at_pose(list(trial.reference()))
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    clouds = []
    for vibration_um in (0.0, 2.0):
        rig.set_motion(
            {
                "vibration_um": vibration_um,
                "vibration_lateral": 0.0,
                "settle_um": 0.0,
                "creep_um_per_min": 0.0,
            }
        )
        seg, *_ = segment_volume(
            rig.scanner.acquire_pattern(PRESETS["half"]), SegmentationParams(), hint
        )
        clouds.append(seg)
    still, shaken = clouds
    ny = still.mask.shape[1]
    d_still = np.full(still.mask.shape, np.nan)
    d_still[still.ij[:, 0], still.ij[:, 1]] = still.points_mm[:, 2]
    d_shaken = np.full(still.mask.shape, np.nan)
    d_shaken[shaken.ij[:, 0], shaken.ij[:, 1]] = shaken.points_mm[:, 2]
    diff = (d_shaken - d_still) * 1000.0
    rows = [j for j in range(ny) if np.count_nonzero(np.isfinite(diff[:, j])) >= 3]
    assert len(rows) > 15, len(rows)
    per_bscan = np.array([np.nanmedian(diff[:, j]) for j in rows])
    b = np.asarray(rows, float)
    per_bscan -= np.polyval(np.polyfit(b, per_bscan, 1), b)  # a tilt's: no volume tells it
    assert float(np.std(per_bscan)) < 0.25, np.std(per_bscan)
