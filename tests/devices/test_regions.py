"""Regions of interest (issue 11, point 1): a window of the scanner's own grid, scanned in a
fraction of the full pattern's time; the pose pipeline reads it in the oct frame; the fast
strategy verifies on windows and gives its verdict on a full scan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from server.devices.interfaces import takes_regions
from server.devices.presets import PRESETS, RegionPattern, grid_window, lateral_pattern, window_of
from server.devices.sim.oct_model import TELESTO_II
from server.devices.sim.realism import RigRealism
from server.devices.sim.rig import SimulatedRig

HALF = PRESETS["half"]
STILL = RigRealism(vibration_um=0.0, drift_um_per_min=0.0)  # one scene for every scan


def test_a_grid_window_is_the_grids_own_a_scans_clipped_to_the_field() -> None:
    w = grid_window(HALF, lo_mm=(1.01, 2.0), hi_mm=(3.0, 3.05))
    assert isinstance(w, RegionPattern)
    assert w.voxel_size_um == HALF.voxel_size_um and w.shape[2] == HALF.shape[2]
    assert w.origin_mm == pytest.approx((1.0, 2.0))  # snapped down to the 40 µm grid
    assert w.shape[:2] == (50, 27)  # 1.00 … 3.00 and 2.00 … 3.08 mm
    assert window_of(w, HALF) == (25, 50)
    clipped = grid_window(HALF, lo_mm=(-1.0, 8.5), hi_mm=(0.5, 12.0))
    assert clipped.origin_mm == pytest.approx((0.0, 8.48))
    assert window_of(clipped, HALF) == (0, 212) and clipped.shape[:2] == (13, 13)
    # Not windows of the half grid: another pitch, an origin off its nodes, beyond the field.
    assert window_of(grid_window(PRESETS["full"], lo_mm=(1, 1), hi_mm=(2, 2)), HALF) is None
    assert window_of(dataclasses.replace(w, origin_mm=(1.01, 2.0)), HALF) is None
    assert window_of(dataclasses.replace(w, origin_mm=(7.0, 2.0)), HALF) is None
    assert window_of(HALF, HALF) == (0, 0) and window_of(lateral_pattern(HALF, 2), HALF) is None


@pytest.mark.parametrize("realism", ["ideal", "rig"])
def test_a_window_sees_what_the_full_scan_sees_there_in_its_share_of_the_time(realism) -> None:
    rig = SimulatedRig(preset="half", realism=realism, seed=4, rig_realism=STILL)
    assert takes_regions(rig.scanner)
    full = rig.scanner.acquire()
    hits_full = rig.scanner.last_hits
    w = grid_window(HALF, lo_mm=(2.0, 2.5), hi_mm=(6.0, 6.5))
    i0, j0 = window_of(w, HALF)
    t0 = rig.clock.now_s()
    roi = rig.scanner.acquire_pattern(w)
    assert rig.clock.now_s() - t0 == pytest.approx(TELESTO_II.acquisition_s(w.shape))
    assert roi.shape == w.shape and roi.origin_mm == pytest.approx((*w.origin_mm, 0.0))
    assert full.origin_mm == (0.0, 0.0, 0.0)
    hits = rig.scanner._patterns[f"window {w.shape[0]}x{w.shape[1]}"].last_hits
    nx, ny, _ = w.shape
    cut = hits_full.depth_mm[i0 : i0 + nx, j0 : j0 + ny]
    assert np.isfinite(cut).sum() > 1000  # the sample is in it
    # The same surface at the same A-scans (the rig's PSF and speckle too; to float32's ray
    # casting, 0.1 µm): only the noise draws differ.
    np.testing.assert_array_equal(np.isfinite(hits.depth_mm), np.isfinite(cut))
    np.testing.assert_allclose(hits.depth_mm, cut, rtol=0, atol=1e-4, equal_nan=True)
    # A second window elsewhere, of the same size: its own place.
    w2 = dataclasses.replace(w, name="moved", origin_mm=(0.4, 0.8))
    rig.scanner.acquire_pattern(w2)
    hits2 = rig.scanner._patterns[f"window {w.shape[0]}x{w.shape[1]}"].last_hits
    cut2 = hits_full.depth_mm[10 : 10 + nx, 20 : 20 + ny]
    np.testing.assert_allclose(hits2.depth_mm, cut2, rtol=0, atol=1e-4, equal_nan=True)


def test_the_simulator_refuses_a_region_off_its_grid_saying_what_it_takes() -> None:
    rig = SimulatedRig(preset="half", realism="ideal", seed=4)
    off = RegionPattern("off", (10, 10, 512), (40.0, 40.0, 6.92), origin_mm=(1.01, 1.0))
    with pytest.raises(ValueError, match="window of half"):
        rig.scanner.acquire_pattern(off)


def test_the_pose_from_a_window_is_the_pose_from_the_full_scan_in_the_oct_frame() -> None:
    from server.estimation.estimator import PoseEstimator, make_reference
    from server.estimation.segmentation import SegmentationParams
    from server.servo.loop import platform_plane_hint

    rig = SimulatedRig(preset="half", realism="rig", seed=4, rig_realism=STILL, sample="fly")
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    params = SegmentationParams()
    reference = make_reference(rig.scanner.acquire(), params=params, platform_plane_hint=hint)
    estimator = PoseEstimator(method="pca+icp", params=params, reference=reference)
    at_reference = reference.T_oct_sample
    full = estimator.estimate(
        rig.scanner.acquire(), platform_plane_hint=hint, previous_T_oct_sample=at_reference
    )
    lo, hi = full.points_mm.min(axis=0), full.points_mm.max(axis=0)
    w = grid_window(HALF, lo_mm=tuple(lo[:2] - 0.3), hi_mm=tuple(hi[:2] + 0.3))
    assert w.shape[0] * w.shape[1] < 0.3 * HALF.shape[0] * HALF.shape[1]
    roi = estimator.estimate(
        rig.scanner.acquire_pattern(w),
        platform_plane_hint=hint,
        previous_T_oct_sample=at_reference,
    )
    assert not roi.quality.touches_fov_border and not full.quality.touches_fov_border
    assert abs(len(roi.points_mm) - len(full.points_mm)) < 0.02 * len(full.points_mm)
    # The window's points in the oct frame (its origin applied; missed, they sit mm off): the
    # centroids agree within the scan-to-scan jitter of the dim edges the noise-floor
    # threshold keeps (~1 µm std per scan); the poses within 2 µm.
    np.testing.assert_allclose(roi.points_mm.mean(axis=0), full.points_mm.mean(axis=0), atol=5e-3)
    dt_mm = np.linalg.norm(roi.T_oct_sample[:3, 3] - full.T_oct_sample[:3, 3])
    R = roi.T_oct_sample[:3, :3].T @ full.T_oct_sample[:3, :3]
    angle_deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert dt_mm < 0.002 and angle_deg < 0.05, (dt_mm, angle_deg)
    # A window that cuts the sample: the cloud touches its border, and the loop is told.
    cut = grid_window(HALF, lo_mm=tuple(lo[:2] + 0.3), hi_mm=tuple(hi[:2] + 0.3))
    part = estimator.estimate(rig.scanner.acquire_pattern(cut), platform_plane_hint=hint)
    assert part.quality.touches_fov_border


# -- the fast plan with windows, pure ---------------------------------------------------------
FULL = PRESETS["full"]
COARSE = lateral_pattern(FULL, 4)
NEAR = [0.001, 0, 0, 0, 0, 0.01]  # within 5 µm / 0.05°
OFF = [0.008, 0, 0, 0, 0, 0.01]  # near, not within
SAMPLE = np.array([[3.0, 4.0, 1.0], [4.2, 4.9, 1.1]])  # a cloud's lateral extent, oct frame


def windowed_plan(**kw):
    from server.servo.strategy import FastParams, FastPlan

    return FastPlan(
        patterns=(FULL, COARSE),
        reference_pattern=FULL,
        tol_t_mm=0.005,
        tol_r_deg=0.05,
        params=FastParams(**kw),
        regions=True,
    )


def test_near_the_goal_the_plan_scans_windows_and_the_verdicts_last_scan_is_full() -> None:
    p = windowed_plan()
    assert p.pattern() == COARSE
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=COARSE) == "running"
    w = p.pattern()
    assert p.is_window(w) and not p.is_window(FULL) and not p.is_window(COARSE)
    # The cloud and 0.4 mm around it, 0.6 mm along the B-scans (x: a strip of plate in each).
    assert w.origin_mm == pytest.approx((2.4, 3.6))
    assert w.shape[:2] == (120, 85)  # 2.4 x 1.7 mm of 20 µm A-scans: 6 % of the full grid's
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=w) == "running"
    assert p.pattern() == FULL  # the series' last scan: the full pattern
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=FULL) == "converged"
    assert "(full; the one before on a window of it)" in p.why


def test_windows_alone_never_earn_the_verdict_and_a_full_scan_off_restarts_them() -> None:
    p = windowed_plan(max_verify=50)
    p.see(SAMPLE)
    p.update(NEAR, pattern=COARSE)
    w = p.pattern()
    for _ in range(10):  # off on every window: the series never reaches its full scan
        p.see(SAMPLE)
        assert p.update(OFF, pattern=w) == "running" and p.pattern() == w
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=w) == "running" and p.pattern() == FULL
    p.see(SAMPLE)
    assert p.update(OFF, pattern=FULL) == "running"  # the full scan disagrees: windows again
    assert p.pattern() == w
    # A window that cut the sample off: no measurement, the full pattern next, and no
    # window again in this run.
    p.see(SAMPLE)
    p.update(NEAR, pattern=p.pattern())  # a window within: the full pattern next
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=FULL) == "converged"
    p = windowed_plan()
    p.see(SAMPLE)
    p.update(NEAR, pattern=COARSE)
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=p.pattern()) == "running"  # a window, within
    assert p.pattern() == FULL
    p.see(SAMPLE)
    assert p.update(OFF, pattern=FULL) == "running"  # off: a window next …
    assert p.is_window(p.pattern())
    p.window_cut()  # … which cut the sample off (the loop does not judge it)
    assert p.pattern() == FULL
    p.see(SAMPLE)
    assert p.update(OFF, pattern=FULL) == "running"
    assert p.is_window(p.pattern())  # placed by the full scan's cloud
    p.window_cut()  # a second cut: no window again in this run
    assert p.pattern() == FULL
    for _ in range(3):
        p.see(SAMPLE)
        p.update(OFF, pattern=FULL)
        assert p.pattern() == FULL
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=FULL) == "running"
    p.see(SAMPLE)
    assert p.update(NEAR, pattern=FULL) == "converged"


def test_no_window_where_it_would_not_pay_or_the_scanner_takes_none() -> None:
    wide = np.array([[0.2, 0.3, 1.0], [7.5, 8.6, 1.0]])  # nearly the whole field
    p = windowed_plan()
    p.see(wide)
    p.update(NEAR, pattern=COARSE)
    assert p.pattern() == FULL
    from server.servo.strategy import FastPlan

    q = FastPlan(patterns=(FULL, COARSE), reference_pattern=FULL, tol_t_mm=0.005, tol_r_deg=0.05)
    q.see(SAMPLE)
    q.update(NEAR, pattern=COARSE)
    assert q.pattern() == FULL
    r = windowed_plan(regions=False)
    r.see(SAMPLE)
    r.update(NEAR, pattern=COARSE)
    assert r.pattern() == FULL


# -- the loop on the simulated rig ------------------------------------------------------------
def reposition(fast_params, *, test: int = 4):
    """A paper trial's placement at the half preset, ``rig`` realism, fast, pca+icp."""
    from server.bench.demo import load_trials, trial_rig
    from server.geometry.transforms import pose_error
    from server.servo.loop import ServoParams

    trial = next(t for t in load_trials() if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig")
    params = ServoParams(method="pca+icp", strategy="fast", fast=fast_params)
    result = setup.loop(params, clock=FixedCompute(setup.rig.clock)).run()
    return result, pose_error(setup.T_ref_true, setup.rig.true_T_oct_sample())


class FixedCompute:
    """The rig's clock, with the loop's compute counted as 30 ms an iteration whatever this
    machine took: the drift, and with it the run, the same on a loaded machine."""

    def __init__(self, clock) -> None:
        self.clock = clock

    def now_s(self) -> float:
        return self.clock.now_s()

    def advance(self, seconds: float, **cause: object) -> None:
        self.clock.advance(0.03, **cause)


def test_the_loop_verifies_on_windows_and_ends_on_a_full_scan_in_less_rig_time() -> None:
    from server.servo.strategy import FastParams

    # (the verdict on a full scan: a window may end the series where it carries a full
    # scan's evidence, tests/servo/test_window_verdict.py)
    result, true = reposition(FastParams(window_verdict=False))
    assert result.state == "converged", result.reason
    assert np.linalg.norm(true[:3]) < 0.015 and np.linalg.norm(true[3:]) < 0.15  # 3x tol
    patterns = [r.pattern for r in result.records]
    assert patterns[-1] == "half" and any(p.startswith("half@") for p in patterns), patterns
    windows = [r for r in result.records if r.pattern.startswith("half@")]
    assert all(r.n_points > 0.9 * result.records[-1].n_points for r in windows)
    # Without windows the same run takes the full pattern where it took windows.
    plain, _ = reposition(FastParams(regions=False, window_verdict=False))
    assert plain.state == "converged", plain.reason
    assert all(r.pattern in ("half", "half/2", "half/4") for r in plain.records)
    assert result.rig_time_s < plain.rig_time_s


def test_a_window_that_cuts_the_sample_off_is_taken_again_on_the_full_pattern() -> None:
    from server.servo.strategy import FastParams

    result, _ = reposition(
        FastParams(region_margin_mm=-0.15, region_plate_margin_mm=0.0)
    )  # inside the cloud: a cut
    cut = [r for r in result.records if r.pattern.startswith("half@")]
    assert len(cut) == 2  # then no window again (max_window_cuts)
    for r in cut:
        assert r.rejected and r.touches_fov_border
        assert not r.move_translation_mm.any()  # not servoed to
        assert result.records[result.records.index(r) + 1].pattern == "half"
    after = result.records[result.records.index(cut[-1]) + 1 :]
    assert after and all(r.pattern == "half" for r in after)
    assert result.state == "converged", result.reason
    # Windows that hold a sliver of the sample (too few points for it): taken again too.
    sliver, _ = reposition(FastParams(region_margin_mm=-0.7, region_plate_margin_mm=0.0))
    assert sliver.state == "converged", sliver.reason
    cut = [r for r in sliver.records if r.pattern.startswith("half@")]
    assert len(cut) == 2 and all(r.rejected for r in cut)
    assert max(r.n_points for r in cut) < 0.25 * sliver.records[-1].n_points  # < min_points
