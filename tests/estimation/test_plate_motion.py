"""The table's axial motion read from the platform's plate alone (issues 21, 24;
``server/estimation/plate_motion.py``): each B-scan's plate depth beyond the plate's plane.
The ant under the simulator's default 0.3 µm rms of vibration read its weakly held roll
0.05-0.15° off from scan to scan, and its reference's own shake biased every put-back by
-0.06°: neither a threshold on the surface's own reading nor one on the residuals to the
reference took it off without taking the roll with it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.estimation.plate_motion import read_plate_motion, shifted_segmentation
from server.estimation.platform_plane import Plane
from server.estimation.segmentation import SegmentationParams, segment
from server.estimation.surface import SurfaceMap

PITCH_UM = (20.0, 20.0, 3.5)
NX, NY = 200, 225


def _motion_um() -> np.ndarray:
    """(ny,) a 10 Hz line of 0.3 µm rms over B-scans 5.3 ms apart, less its linear part."""
    t = np.arange(NY) * 5.3e-3
    z = 0.3 * math.sqrt(2.0) * np.sin(2 * math.pi * 10.0 * t + 0.7)
    A = np.column_stack([np.ones(NY), np.arange(NY)])
    return z - A @ np.linalg.lstsq(A, z, rcond=None)[0]


def _surface(motion_um: np.ndarray, *, plate_hidden: bool = False) -> SurfaceMap:
    """A plate 2.9 mm deep leaning 0.4° against the segmentation's plane, a strip of tape
    60 µm proud over the first quarter of the B-scans, holes, a sample's bump in the middle,
    0.15 µm of depth noise, every A-scan of a B-scan moved by its ``motion_um``."""
    rng = np.random.default_rng(3)
    x = (np.arange(NX) + 0.5) * PITCH_UM[0] / 1000.0
    y = (np.arange(NY) + 0.5) * PITCH_UM[1] / 1000.0
    X, Y = np.meshgrid(x, y, indexing="ij")
    depth = 2.9 + math.tan(math.radians(0.4)) * (Y - 2.0) + 0.0002 * X
    depth[:, : NY // 4] -= 0.06  # the tape
    r2 = ((X - 2.0) / 0.4) ** 2 + ((Y - 2.25) / 1.0) ** 2
    bump = r2 < 1.0
    depth[bump] -= 0.5 * np.sqrt(1.0 - r2[bump])
    depth += rng.normal(0.0, 0.15e-3, depth.shape) + motion_um[None, :] / 1000.0
    k = np.round(depth / (PITCH_UM[2] / 1000.0)).astype(np.int32)
    holes = (X - 1.0) ** 2 + (Y - 3.5) ** 2 < 0.3**2
    if plate_hidden:  # a liquid whose delay puts the plate beyond the range
        holes |= ~bump
    k[holes] = -1
    depth[holes] = np.nan
    return SurfaceMap(
        depth_mm=depth,
        intensity=np.where(k >= 0, 200, 0).astype(np.uint16),
        k_index=k,
        voxel_size_um=PITCH_UM,
        n_depth=1024,
    )


def _plane() -> Plane:
    return Plane.oriented([2.0, 2.25, 2.9], [0.0, 0.0, 1.0])


def test_the_plate_reads_each_bscans_motion_past_a_tape_a_hole_and_a_lean() -> None:
    truth = _motion_um()
    read = read_plate_motion(_surface(truth), _plane())
    assert read is not None
    assert read.covered > 0.95
    err_um = read.offsets_mm * 1000.0 - truth
    assert np.sqrt(np.mean(err_um**2)) < 0.03, np.sqrt(np.mean(err_um**2))
    assert read.rms_um == pytest.approx(float(np.sqrt(np.mean(truth**2))), abs=0.03)
    assert np.all(read.sigma_mm[np.isfinite(read.sigma_mm)] < 0.05e-3)


def test_a_hidden_plate_reads_nothing_rather_than_the_sample() -> None:
    assert read_plate_motion(_surface(_motion_um(), plate_hidden=True), _plane()) is None
    assert read_plate_motion(_surface(_motion_um()), None) is None


def test_the_correction_moves_each_bscans_points_and_keeps_the_rest() -> None:
    truth = _motion_um()
    surface = _surface(truth)
    seg = segment(surface, params=SegmentationParams(), platform_plane_hint=_plane_hint())
    read = read_plate_motion(surface, seg.platform)
    assert read is not None and seg.n_points > 100
    moved = shifted_segmentation(seg, surface, read)
    assert np.array_equal(moved.mask, seg.mask)
    dz_um = (seg.points_mm[:, 2] - moved.points_mm[:, 2]) * 1000.0
    np.testing.assert_allclose(dz_um, read.offsets_mm[seg.ij[:, 1]] * 1000.0, atol=1e-9)
    assert seg.detail_points_mm is not None and moved.detail_points_mm is not None
    assert moved.detail_points_mm.shape == seg.detail_points_mm.shape
    # The sample's points, corrected, lie where they would without the motion.
    still = _surface(np.zeros(NY)).depth_mm[seg.ij[:, 0], seg.ij[:, 1]]
    before = np.sqrt(np.mean((seg.points_mm[:, 2] - still) ** 2)) * 1000.0
    after = np.sqrt(np.mean((moved.points_mm[:, 2] - still) ** 2)) * 1000.0
    assert before > 0.25 and after < 0.04, (before, after)


def _plane_hint() -> tuple[list[float], list[float]]:
    return [2.0, 2.25, 2.9], [0.0, 0.0, -1.0]


@pytest.mark.parametrize("rms_um", [1.0, 3.0, 5.0, 8.0])
def test_a_strongly_vibrating_table_is_read_whole(rms_um: float) -> None:
    """A table swinging beyond a level's ±4 µm spread its plate's heights over several
    histogram peaks, each read as a level of its own, so that each B-scan was read from the
    nearest: 3 and 8 µm rms read 2.4 and 2.9 µm here (1.1-1.6 and 0.7-1.5 on the simulator's
    fly), and the bound's table floor (``trace_bound.TABLE_FLOOR``) and the correction took a
    fraction of it. What is left: the tape's B-scans, read on the tape's level alone, lose
    their mean motion to it (~6 % of the rms here, as at 0.3 µm)."""
    truth = _motion_um() * (rms_um / 0.3)
    read = read_plate_motion(_surface(truth), _plane())
    assert read is not None
    assert read.covered > 0.95
    err_um = read.offsets_mm * 1000.0 - truth
    assert np.sqrt(np.mean(err_um**2)) < 0.1, np.sqrt(np.mean(err_um**2))
    assert read.rms_um == pytest.approx(float(np.sqrt(np.mean(truth**2))), rel=0.02)
