"""The fast surface extraction (``surface_fast``, numba) against the plain numpy one, its
oracle: the same detections, intensities and rejections, depths within 1e-6 voxel, on
seeded random volumes (noise, runs, lone bright voxels, saturated peaks, streaks, surfaces
at the top and the bottom of the depth range), on simulated C-scans (ideal and rig realism,
quarter and half presets, several samples) and on edge cases (issue 11 point 3). The same
for the segmentation's fast kernels (``segmentation_fast``): the same mask and points."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation import implementation, platform_plane, segmentation, surface
from server.estimation.fast import onset as surface_onset
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.fast import surface as surface_fast
from server.estimation.segmentation import (
    Segmentation,
    SegmentationParams,
    detect_surface,
    median_filter,
    segment,
)
from server.estimation.surface import SurfaceMap, extract_surface
from server.servo.loop import platform_plane_hint

pytestmark = pytest.mark.skipif(not surface_fast.available, reason="numba is not installed")


def assert_same(fast: SurfaceMap, plain: SurfaceMap, label: str = "") -> None:
    """Identical detections; depths equal within 1e-6 voxel."""
    np.testing.assert_array_equal(fast.k_index, plain.k_index, err_msg=f"k_index {label}")
    np.testing.assert_array_equal(fast.intensity, plain.intensity, err_msg=f"intensity {label}")
    np.testing.assert_array_equal(fast.rejected, plain.rejected, err_msg=f"rejected {label}")
    np.testing.assert_array_equal(
        np.isnan(fast.depth_mm), np.isnan(plain.depth_mm), err_msg=f"valid {label}"
    )
    dz_mm = plain.voxel_size_um[2] / 1000.0
    np.testing.assert_allclose(
        fast.depth_mm, plain.depth_mm, rtol=0, atol=1e-6 * dz_mm, err_msg=f"depth {label}"
    )
    assert fast.threshold == plain.threshold


def both(data: np.ndarray, voxel_um: tuple[float, float, float], **kw: Any) -> None:
    plain = extract_surface(data, voxel_um, implementation="plain", **kw)
    for workers in (1, 2):
        fast = extract_surface(data, voxel_um, implementation="fast", workers=workers, **kw)
        assert_same(fast, plain, f"{kw} workers={workers}")


def random_volume(rng: np.random.Generator, shape: tuple[int, int, int], dtype: Any) -> np.ndarray:
    """Noise around a threshold of ~90 (lone voxels and short runs cross it), surfaces with
    a peak (some clipped at the top), saturated runs, streaks, onsets anywhere in depth."""
    top = int(np.iinfo(dtype).max)
    nz = shape[2]
    vol = rng.integers(0, 96, size=shape).astype(np.int64)
    flat = vol.reshape(-1, nz)
    for a in range(len(flat)):
        kind = rng.integers(0, 6)
        k0 = int(rng.integers(0, nz))
        if kind == 0:  # a surface: rise, peak (maybe clipped), decay into the bulk
            peak = int(rng.choice([110, 150, 199, 201, 230, top - 1, top]))
            profile = [80, 95, peak - 40, peak, peak - 20, peak - 60, 120, 100, 93]
            m = min(len(profile), nz - k0)
            flat[a, k0 : k0 + m] = profile[:m]
        elif kind == 1:  # a clipped plateau of 1..5 top samples
            length = int(rng.integers(1, 6))
            flat[a, k0 : k0 + length] = top
        elif kind == 2:  # a streak over most of the depth, maybe a clipped peak in it
            flat[a] = rng.integers(91, 180, size=nz)
            if rng.random() < 0.5:
                flat[a, k0 : k0 + int(rng.integers(1, 4))] = top
        elif kind == 3:  # a lone bright voxel above a run
            flat[a, k0] = int(rng.integers(91, 255))
            k1 = min(nz - 1, k0 + int(rng.integers(2, 12)))
            flat[a, k1 : k1 + 3] = 140
        elif kind == 4:  # background only, rarely above
            flat[a] = rng.integers(0, 92, size=nz)
    return np.clip(vol, 0, top).astype(dtype)


@pytest.mark.parametrize("seed", range(6))
def test_random_volumes(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(seed)
    # Small chunks and slices: the plain code's chunk edges (its peak window reads on into
    # the next A-scans, clipped at the chunk's end) and the fast path's thread slices.
    monkeypatch.setattr(surface_fast, "_MIN_SLICE", 16)
    for case in range(12):
        dtype = np.uint16 if case % 4 == 3 else np.uint8
        nz = int(rng.choice([9, 17, 40, 64, 133, 300]))
        shape = (int(rng.integers(5, 12)), int(rng.integers(5, 12)), nz)
        data = random_volume(rng, shape, dtype)
        monkeypatch.setattr(surface, "_CHUNK_VOXELS", nz * int(rng.integers(1, 40)))
        strong = rng.choice([None, 150, 200])
        top = int(np.iinfo(dtype).max)
        kw: dict[str, Any] = dict(
            threshold=int(rng.choice([90, 92, 100])),
            run_length=int(rng.integers(1, 5)),
            strong_threshold=None if strong is None else int(strong),
            saturated_samples=int(rng.integers(0, 4)),
            saturation_level=None if rng.random() < 0.7 else top - 30,
            streak_fraction=[None, 0.3, 0.5][int(rng.integers(0, 3))],
            depth=["crossing", "peak"][int(rng.integers(0, 2))],
            peak_reach_um=float(rng.choice([3.0, 12.0, 40.0])),
            clipped_depth=bool(rng.random() < 0.6),
        )
        voxel = (20.0, 20.0, float(rng.choice([3.46, 6.92, 13.84])))
        both(data, voxel, **kw)


@pytest.mark.parametrize("threshold", [30, 90, 127, 128, 200, 254])
def test_the_word_search_on_long_a_scans(threshold: int) -> None:
    """A-scans of whole blocks and words (``_first_above_words``), and of a block and a tail
    (264 samples), onsets anywhere in them, thresholds either side of 128."""
    rng = np.random.default_rng(threshold)
    for nz in (128, 264, 1024):
        data = rng.integers(0, max(threshold - 5, 1), size=(9, 7, nz)).astype(np.uint8)
        flat = data.reshape(-1, nz)
        for a in range(len(flat)):
            k0 = int(rng.integers(0, nz))
            m = min(4, nz - k0)
            flat[a, k0 : k0 + m] = rng.integers(threshold + 1, 256, m)
        flat[0] = 0  # no onset at all
        flat[1, -1] = min(threshold + 1, 255)  # the last sample only
        assert surface_onset.words_of(flat, threshold)[1]  # the word path runs
        kw: dict[str, Any] = dict(threshold=threshold, run_length=2, depth="peak")
        both(data, (20.0, 20.0, 3.46), **kw)
        both(data, (20.0, 20.0, 3.46), **{**kw, "run_length": 1, "depth": "crossing"})


@pytest.mark.parametrize(
    ("preset", "realism", "sample"),
    [
        ("quarter", "ideal", "fly"),
        ("quarter", "rig", "ant"),
        ("quarter", "rig", "branch"),
        ("half", "ideal", "branch"),
        ("half", "rig", "fly"),
        ("half", "rig", "degraded-fly"),
    ],
)
def test_simulated_volumes(preset: str, realism: str, sample: str) -> None:
    rig = SimulatedRig(preset=preset, sample=sample, seed=3, realism=realism)  # type: ignore[arg-type]
    rig.place_sample_at_pose(np.array([4.0, 4.5, 1.0, 5.0, -3.0, 10.0]))
    volume = rig.scanner.acquire()
    for params in (
        SegmentationParams(),
        SegmentationParams(surface_depth="crossing", clipped_depth=False),
        SegmentationParams(adaptive_threshold=False),  # the fixed byte
    ):
        plain = _detect(volume, params, "plain")
        fast = _detect(volume, params, "fast")
        assert_same(fast, plain, f"{preset} {realism} {sample} {params}")
        assert plain.valid.sum() > 100  # the sample and the platform were seen


def _detect(volume: Any, params: SegmentationParams, impl: str) -> SurfaceMap:
    old = surface.DEFAULT_IMPLEMENTATION
    surface.DEFAULT_IMPLEMENTATION = impl  # type: ignore[assignment]
    try:
        return detect_surface(volume.data, volume.voxel_size_um, params=params)
    finally:
        surface.DEFAULT_IMPLEMENTATION = old


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_edge_cases(dtype: Any) -> None:
    top = int(np.iinfo(dtype).max)
    voxel = (20.0, 20.0, 3.46)
    variants: list[dict[str, Any]] = [
        dict(threshold=90),
        dict(threshold=90, run_length=1, strong_threshold=200, depth="peak"),
        dict(
            threshold=90,
            run_length=2,
            saturated_samples=2,
            streak_fraction=0.5,
            depth="peak",
            clipped_depth=True,
        ),
        dict(threshold=0, run_length=3, saturated_samples=1, streak_fraction=1.0, depth="peak"),
    ]
    volumes = {
        "zeros": np.zeros((3, 4, 32), dtype),
        "top": np.full((3, 4, 32), top, dtype),
        "one deep": np.array([0, 91, 200, top], dtype).reshape(2, 2, 1),
        "shorter than the run": np.full((2, 3, 2), 120, dtype),
    }
    edges = np.zeros((4, 3, 32), dtype)
    edges[0, :, 0] = 255  # single voxels at the top ...
    edges[1, :, -1] = 255  # ... and at the bottom
    edges[2, :, 0:2] = 120  # runs at the top and the bottom
    edges[3, :, -2:] = 120
    edges[:, 1, :] = edges[:, 1, :] // 2 + 60  # dimmer copies, under the strong threshold
    volumes["edges"] = edges
    for name, data in volumes.items():
        for kw in variants:
            plain = extract_surface(data, voxel, implementation="plain", **kw)
            fast = extract_surface(data, voxel, implementation="fast", **kw)
            assert_same(fast, plain, f"{name} {kw}")
    # What the edges give, not only that both agree: the top voxel is a surface at z = 0.
    got = extract_surface(edges, voxel, threshold=90, run_length=1, implementation="fast")
    assert (got.k_index[0] == 0).all() and (got.depth_mm[0] == 0.0).all()
    assert (got.k_index[1, [0, 2]] == 31).all()
    assert (extract_surface(volumes["zeros"], voxel, threshold=90).k_index == -1).all()


def test_default_is_fast_and_plain_is_selectable() -> None:
    assert surface.DEFAULT_IMPLEMENTATION == "fast"
    data = np.zeros((2, 2, 8), np.uint8)
    with pytest.raises(ValueError, match="implementation"):
        extract_surface(data, (1.0, 1.0, 1.0), threshold=90, implementation="quick")  # type: ignore[arg-type]


def test_warm_up_compiles() -> None:
    assert surface_fast.warm_up() >= 0.0  # compiled (or loaded from the cache) once more


class _plain_segmentation:
    """Within it, the segmentation's plain implementation."""

    def __enter__(self) -> None:
        self.old = implementation.SEGMENTATION
        implementation.SEGMENTATION = "plain"

    def __exit__(self, *exc: object) -> None:
        implementation.SEGMENTATION = self.old


def _segment(surface_map: SurfaceMap, impl: str, **kw: Any) -> Segmentation:
    old = implementation.SEGMENTATION
    implementation.SEGMENTATION = impl  # type: ignore[assignment]
    try:
        return segment(surface_map, **kw)
    finally:
        implementation.SEGMENTATION = old


@pytest.mark.parametrize(
    ("preset", "sample", "hinted"),
    [("quarter", "ant", True), ("half", "fly", True), ("half", "branch", False)],
)
def test_segmentation_fast_is_the_plain(preset: str, sample: str, hinted: bool) -> None:
    rig = SimulatedRig(
        preset=preset,
        sample=sample,
        seed=5,
        realism="rig",
        calibration_error=CalibrationError(1.0, 0.2),
    )
    rig.place_sample_at_pose(np.array([4.0, 4.5, 1.0, 5.0, -3.0, 10.0]))
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform()) if hinted else None
    volume = rig.scanner.acquire()
    params = SegmentationParams()
    surface_map = detect_surface(volume.data, volume.voxel_size_um, params=params)
    plain = _segment(surface_map, "plain", params=params, platform_plane_hint=hint)
    fast = _segment(surface_map, "fast", params=params, platform_plane_hint=hint)
    assert plain.n_points > 100
    np.testing.assert_array_equal(fast.mask, plain.mask)
    np.testing.assert_array_equal(fast.detail_mask, plain.detail_mask)
    np.testing.assert_array_equal(fast.points_mm, plain.points_mm)
    np.testing.assert_array_equal(fast.detail_points_mm, plain.detail_points_mm)
    assert fast.touches_fov_border == plain.touches_fov_border
    assert fast.n_components == plain.n_components


def test_segmentation_kernels_on_random_images() -> None:
    from scipy import ndimage

    rng = np.random.default_rng(7)
    for shape in [(1, 1), (1, 7), (6, 1), (2, 2), (17, 23), (40, 31)]:
        image = rng.normal(size=shape).astype(np.float32)
        image[rng.random(shape) < 0.2] = 1.0e6  # missing pixels, as in ``segment``
        np.testing.assert_array_equal(segmentation_fast.median3(image), median_filter(image, 3))
        mask = rng.random(shape) < 0.3
        plain = _plain_segmentation()
        with plain:
            for erode in (True, False):
                np.testing.assert_array_equal(
                    segmentation_fast.box3(mask, erode=erode),
                    segmentation._box3(mask, erode=erode),
                )
        x_mm, y_mm = np.arange(shape[0]) * 0.02, np.arange(shape[1]) * 0.02
        grid = platform_plane.DepthGrid(x_mm, y_mm, image)
        plane = segmentation.Plane.oriented(rng.normal(size=3), rng.normal(size=3))
        fast_h = grid.height(plane)
        with plain:
            plain_h = grid.height(plane)
        np.testing.assert_array_equal(fast_h, plain_h)  # bit for bit
        valid = image < 1.0e5
        keep = segmentation_fast.median_keep(image, valid, 0.5)
        np.testing.assert_array_equal(
            keep, valid & (np.abs(image - median_filter(image, 3)) <= 0.5)
        )
        depth64 = image.astype(np.float64) + 1e-9
        expected_depth = depth64.astype(np.float32)
        np.copyto(expected_depth, np.float32(1.0e6), where=~mask)
        np.testing.assert_array_equal(
            segmentation_fast.depth_image(depth64, mask, 1.0e6), expected_depth
        )
        for half_mm, max_points in ((0.5, 1000), (1.5, 1000), (1.5, 7), (1.5, 1)):
            with plain:
                expected_band = grid.band(mask, plane, half_mm, max_points)
            got_band = grid.band(mask, plane, half_mm, max_points)
            np.testing.assert_array_equal(got_band, expected_band)  # the same points, in order
            assert len(got_band) <= max_points
        for iterations in (1, 2, 5):
            np.testing.assert_array_equal(
                segmentation_fast.dilate_cross(mask, iterations),
                ndimage.binary_dilation(mask, iterations=iterations),
            )
        for density in (0.1, 0.3, 0.5, 0.7, 1.0):
            m = rng.random(shape) < density
            labels, n = segmentation_fast.label8(m)
            expected, n_expected = ndimage.label(m, structure=np.ones((3, 3), bool))
            assert n == n_expected
            np.testing.assert_array_equal(labels, expected)  # scipy's numbering too
            _, sizes = segmentation_fast.label8_sizes(m)
            expected_sizes = np.bincount(expected.ravel(), minlength=n + 1)
            expected_sizes[0] = 0
            np.testing.assert_array_equal(sizes, expected_sizes)
            good = rng.random(n + 1) < 0.5
            np.testing.assert_array_equal(
                segmentation_fast.select_labels(labels, good), good[labels]
            )


def test_the_plane_refinement_fits_as_the_plain_one() -> None:
    """The fast refinement (its band's points and trimmed fits as kernels) lands on the plain
    one's plane: a tilted plate with a sample on it and outliers, hinted ~0.2 mm and ~1° off."""
    rng = np.random.default_rng(3)
    nx, ny = 120, 90
    x_mm, y_mm = np.arange(nx) * 0.02 + 0.01, np.arange(ny) * 0.02 + 0.01
    X, Y = np.meshgrid(x_mm, y_mm, indexing="ij")
    depth = 1.5 + 0.03 * X - 0.02 * Y + rng.normal(scale=0.003, size=X.shape)
    bump = (X - 1.2) ** 2 + (Y - 0.9) ** 2 < 0.16
    depth[bump] -= 0.3  # the sample, proud of the plate
    outliers = rng.random(X.shape) < 0.02
    depth[outliers] += rng.normal(scale=0.1, size=int(outliers.sum()))
    grid = platform_plane.DepthGrid(x_mm, y_mm, depth.astype(np.float32))
    mask = rng.random(X.shape) < 0.9
    true_normal = np.array([0.03, -0.02, -1.0]) / np.linalg.norm([0.03, -0.02, -1.0])
    hint = segmentation.Plane.oriented(
        np.array([1.0, 1.0, 1.5 + 0.03 - 0.02 + 0.2]), true_normal + np.array([0.015, 0.0, 0.0])
    )
    kw: dict[str, Any] = {"search_mm": 0.5, "min_band_mm": 0.02}
    fast = segmentation.refine_plane(grid, mask, hint, **kw)
    with _plain_segmentation():
        plain = segmentation.refine_plane(grid, mask, hint, **kw)
    np.testing.assert_allclose(fast.normal, plain.normal, atol=1e-12)
    np.testing.assert_allclose(fast.height(plain.point_mm), 0.0, atol=1e-12)
    assert float(np.degrees(np.arccos(abs(fast.normal @ true_normal)))) < 0.2  # it did refine


def test_peak_windows_past_the_a_scans_end(monkeypatch: pytest.MonkeyPatch) -> None:
    """A surface rising to the A-scan's end: the plain code's peak window reads on into the
    next A-scan, or repeats the chunk's last sample on a chunk's last A-scan; every offset
    from the end on chunk-last A-scans (chunks of 5, 45 A-scans: a % 9 takes all values)."""
    nz = 24
    monkeypatch.setattr(surface, "_CHUNK_VOXELS", 5 * nz)
    flat = np.zeros((45, nz), np.uint8)
    flat[:, :3] = [80, 85, 60]  # what a window reads past the previous A-scan's end
    for a in range(45):
        k0 = nz - 1 - a % 9
        flat[a, k0:] = 120 + 15 * np.arange(nz - k0)
    data = flat.reshape(5, 9, nz)
    for reach_um in (3.46, 12.0, 40.0):
        kw: dict[str, Any] = dict(
            threshold=90, run_length=1, depth="peak", peak_reach_um=reach_um, workers=1
        )
        plain = extract_surface(data, (20.0, 20.0, 3.46), implementation="plain", **kw)
        fast = extract_surface(data, (20.0, 20.0, 3.46), implementation="fast", **kw)
        assert_same(fast, plain, f"reach {reach_um}")


def test_the_plain_median_of_a_one_row_image() -> None:
    """The oracle itself: a one-row image's windows were views of one padded row, which the
    sorting network's in-place exchanges overwrote (found by the fast path's test)."""
    from scipy import ndimage

    image = np.array([[3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0]], np.float32)
    expected = ndimage.median_filter(image, size=3, mode="nearest")
    np.testing.assert_array_equal(median_filter(image, 3), expected)
    np.testing.assert_array_equal(segmentation_fast.median3(image), expected)


def test_surface_map_points_fast_is_the_plain(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    for shape in [(1, 1), (1, 9), (7, 1), (23, 17)]:
        k = rng.integers(-1, 50, size=shape).astype(np.int32)
        depth = np.where(k >= 0, rng.random(shape), np.nan)
        sm = SurfaceMap(
            depth_mm=depth,
            intensity=np.zeros(shape, np.uint16),
            k_index=k,
            voxel_size_um=(20.0, 15.0, 3.46),
            n_depth=64,
            threshold=90,
            rejected=np.zeros(shape, bool),
        )
        for mask in (None, rng.random(shape) < 0.5, np.zeros(shape, bool)):
            fast = sm.points(mask)
            monkeypatch.setattr(surface, "DEFAULT_IMPLEMENTATION", "plain")
            plain = sm.points(mask)
            monkeypatch.undo()
            for a, b in zip(fast, plain, strict=True):
                assert a.dtype == b.dtype and a.shape == b.shape
                np.testing.assert_array_equal(a, b)


def test_the_pipeline_kernels_warm_up_in_the_background(caplog: pytest.LogCaptureFixture) -> None:
    """``serve`` compiles (or loads) the pipeline's kernels on a thread of their own before
    the first acquisition needs them, and says so in its log."""
    import logging

    from server.estimation import kernels

    with caplog.at_level(logging.INFO, logger="octservo.servo"):
        thread = kernels.warm_up_in_background()
        thread.join(timeout=300)
    assert not thread.is_alive() and thread.daemon
    assert any("kernels ready in" in r.getMessage() for r in caplog.records), caplog.text


def test_the_slices_are_shared_with_the_caller_and_a_busy_pool_is_no_deadlock() -> None:
    """The calling thread takes slices too (``surface_fast._shared``): every slice done once,
    on both threads where the pool's is free; where the pool's only thread is busy (with a
    caller's own task, say), the caller does them all and does not wait for it."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    slices = [(lo, lo + 1) for lo in range(40)]
    with ThreadPoolExecutor(1) as pool:
        done: list[tuple[int, str]] = []
        surface_fast._shared(
            slices, lambda lo, hi: done.append((lo, threading.current_thread().name)), 2, pool
        )
        assert sorted(lo for lo, _ in done) == list(range(40))
        release = threading.Event()
        busy = pool.submit(release.wait, 60)
        done.clear()
        surface_fast._shared(slices, lambda lo, hi: done.append((lo, "")), 2, pool)
        assert sorted(lo for lo, _ in done) == list(range(40)) and not busy.done()
        release.set()
    # And the volume's detection through it: as on one thread.
    rng = np.random.default_rng(5)
    data = random_volume(rng, (80, 60, 40), np.uint8)
    kw: dict[str, Any] = dict(threshold=90, run_length=2, saturated_samples=2, depth="peak")
    one = extract_surface(data, (20.0, 20.0, 3.46), workers=1, **kw)
    assert surface_fast._MIN_SLICE * 2 <= 80 * 60
    assert_same(extract_surface(data, (20.0, 20.0, 3.46), workers=2, **kw), one)
