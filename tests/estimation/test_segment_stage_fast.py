"""The segment stage's fast steps (issue 27) against the plain code they replace: the mean
A-scan's window sums read four windows at a time (``fast.profile``), the A-scans about a plane
decided by a product unless near the band's edge (``fast.near_plane``), the plate's rows
walked where they lie (``fast.plate.row_points``), and the plate's reading run beside the
segmentation's debris steps (``pipeline``): the same answers to the bit."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation import pipeline, platform_shift, threads
from server.estimation.fast import near_plane as near_plane_fast
from server.estimation.fast import plate as plate_fast
from server.estimation.fast import profile as profile_fast
from server.estimation.segmentation import SegmentationParams
from server.servo.observe import acquire


def _plain_sums(flat: np.ndarray, starts: np.ndarray, reach: int) -> np.ndarray:
    at = starts[:, None] - np.arange(reach)[None, :]
    return np.asarray(flat[at], np.int64).sum(axis=0) if len(starts) else np.zeros(reach, int)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_the_window_sums_are_the_gathers_sums(dtype: type) -> None:
    rng = np.random.default_rng(0)
    top = int(np.iinfo(dtype).max)
    for n in (0, 1, 2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 3001):  # the eight-at-a-time loop, its tail
        for reach in (1, 2, 5, 176):
            flat = rng.integers(0, top + 1, 50_000).astype(dtype)
            flat[:100] = top  # the largest samples: no narrow type's overflow
            starts = np.sort(rng.integers(reach - 1, len(flat), n))
            starts[: min(n, 3)] = reach - 1  # windows at the array's start, repeated
            fast = profile_fast.window_sums(flat, starts, reach)
            assert np.array_equal(fast, _plain_sums(flat, starts, reach)), (n, reach)


def test_the_plane_band_is_the_quotients_on_its_edges() -> None:
    rng = np.random.default_rng(1)
    nx, ny = 37, 53
    x, y = (np.arange(nx) + 0.5) * 0.02, (np.arange(ny) + 0.5) * 0.0133
    for trial in range(40):
        normal = rng.normal(0.0, 0.05, 3) + np.array([0.0, 0.0, -1.0])
        normal /= np.linalg.norm(normal)
        p = np.array([0.4, 0.3, rng.uniform(0.5, 4.0)])
        half = float(rng.choice([0.0005, 0.015, 0.1]))
        zp = p[2] - (normal[0] * (x[:, None] - p[0]) + normal[1] * (y[None, :] - p[1])) / normal[2]
        # Depths on the band's edges and an ulp either side of them, and anywhere about it.
        side = rng.choice([-1.0, 1.0], (nx, ny))
        depth = zp + side * half
        nudge = rng.integers(-2, 3, (nx, ny))
        depth = np.where(nudge > 0, np.nextafter(depth, np.inf), depth)
        depth = np.where(nudge < 0, np.nextafter(depth, -np.inf), depth)
        loose = rng.random((nx, ny)) < 0.3
        depth[loose] = zp[loose] + rng.uniform(-3 * half, 3 * half, int(loose.sum()))
        k = np.where(rng.random((nx, ny)) < 0.1, -1, 5).astype(np.int32)
        depth[rng.random((nx, ny)) < 0.02] = np.nan  # a return without a depth: never near
        k = np.where(rng.random((nx, ny)) < 0.3, 40, k).astype(np.int32)
        for min_k in (0, 30):  # the profile's windows' reach: the returns from that sample on
            fast = near_plane_fast.near(depth, k, x, y, p, normal, half, min_k=min_k)
            plain = np.flatnonzero((k >= min_k) & (np.abs(depth - zp) <= half))
            assert np.array_equal(fast, plain), (trial, min_k)


def test_the_plates_rows_are_the_masks_points() -> None:
    rng = np.random.default_rng(2)
    for nx, ny, step in ((1, 1, 1), (5, 3, 2), (40, 31, 4), (41, 31, 4), (400, 45, 7)):
        k = np.where(rng.random((nx, ny)) < 0.3, -1, 3).astype(np.int32)
        depth = np.where(k >= 0, rng.uniform(1.0, 3.0, (nx, ny)), np.nan)
        x, y = (np.arange(nx) + 0.5) * 0.02, (np.arange(ny) + 0.5) * 0.01
        pts, col = plate_fast.row_points(k, depth, x, y, step)
        mask = np.zeros((nx, ny), np.bool_)
        mask[::step] = True
        ij_plain = np.argwhere(mask & (k >= 0))
        pts_plain = np.column_stack([x[ij_plain[:, 0]], y[ij_plain[:, 1]], depth[mask & (k >= 0)]])
        assert np.array_equal(col, ij_plain[:, 1]) and np.array_equal(pts, pts_plain)


def test_the_plate_read_beside_segments_as_read_after(monkeypatch: pytest.MonkeyPatch) -> None:
    rig = SimulatedRig(
        preset="quarter",
        sample="fly",
        seed=4,
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
    )
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    params = SegmentationParams()
    outs = []
    for workers in (2, 1):  # on the pool, then in line (one usable core)
        monkeypatch.setattr(threads, "default_workers", lambda w=workers: w)
        outs.append(pipeline.segment_volume(scan.volume, params, scan.hint))
    (seg_a, thr_a, _, off_a), (seg_b, thr_b, _, off_b) = outs
    assert seg_a.platform is not None and seg_b.platform is not None
    assert np.array_equal(seg_a.points_mm, seg_b.points_mm)
    assert seg_a.detail_points_mm is not None and seg_b.detail_points_mm is not None
    assert np.array_equal(seg_a.detail_points_mm, seg_b.detail_points_mm)
    assert np.array_equal(seg_a.platform.normal, seg_b.platform.normal)
    assert (thr_a, off_a) == (thr_b, off_b)


def test_a_failed_reading_beside_raises_at_its_result(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail() -> None:
        raise ValueError("no plate")

    for workers in (2, 1):
        monkeypatch.setattr(threads, "default_workers", lambda w=workers: w)
        with pytest.raises(ValueError, match="no plate"):
            threads.beside(fail).result()


def test_no_segment_stage_kernel_indexes_outside_its_arrays(tmp_path: Path) -> None:
    # As ``test_speed_oracles_2d``'s: compiled with NUMBA_BOUNDSCHECK=1 in a process of its
    # own, an index out of bounds raises instead of corrupting the heap.
    code = textwrap.dedent(
        """
        import numpy as np
        from server.estimation.fast import near_plane, plate, profile
        rng = np.random.default_rng(0)
        for n in (0, 1, 3, 4, 5, 301):
            flat = rng.integers(0, 256, 4000).astype(np.uint8)
            profile.window_sums(flat, np.sort(rng.integers(175, 4000, n)), 176)
        for nx, ny, step in ((1, 1, 1), (9, 7, 2), (10, 7, 4)):
            k = np.where(rng.random((nx, ny)) < 0.5, -1, 2).astype(np.int32)
            depth = rng.uniform(1.0, 2.0, (nx, ny))
            x, y = np.arange(nx) * 0.01, np.arange(ny) * 0.01
            plate.row_points(k, depth, x, y, step)
            near_plane.near(depth, k, x, y, np.array([0.0, 0.0, 1.5]), np.eye(3)[2], 0.9)
        """
    )
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    run = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-2000:]


def test_the_hints_own_plane_is_told_as_allclose_tells_it() -> None:
    rng = np.random.default_rng(3)
    steps = np.array([0.0, 1e-13, 1e-12, 1e-10, 1e-9, 2e-9, np.inf, np.nan])
    for _ in range(3000):
        a = rng.normal(size=3)
        b = a + rng.choice(steps, 3) * rng.choice([-1.0, 1.0], 3)
        if rng.random() < 0.1:
            a[0] = b[0] = np.inf  # equal infinities: close
        for atol in (1e-9, 1e-12):
            with np.errstate(invalid="ignore"):
                expected = np.allclose(a, b, rtol=0.0, atol=atol)
            assert platform_shift._within(a, b, atol) == expected, (a, b, atol)
