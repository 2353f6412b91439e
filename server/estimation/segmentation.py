"""Segmentation of the surface map: keep the sample, drop the holder, speckle and debris
(SPEC §2.3; the paper used PCL).

The surface is a depth image on the A-scan grid, so this is cheap 2D image work:

1. speckle outliers: pixels whose depth leaves the local 3x3 median by more than a
   tolerance (a sorting network of min/max, ~20x faster than ``ndimage.median_filter``);
2. the sample holder: the platform's plane, known approximately from the robot's pose (the
   hint: from the hand-eye estimate and the hexapod's reported pose, off by ~1° and
   ~0.2 mm), refined by an iteratively trimmed least-squares fit of the points near it; or,
   without a hint, found by RANSAC when one plane holds a large share of the points, spans
   the field of view and has nothing beyond it. Points within a margin above the plane and
   all beyond it (holes, shadows, noise below the plate) go;
3. debris (dust, fibres, tape edges): a morphological opening, then connected components;
   the largest is the sample, with every other component of at least a fraction of it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.estimation import implementation
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.platform_plane import DepthGrid, Plane, fit_platform_plane, refine_plane
from server.estimation.segmentation_params import SegmentationParams
from server.estimation.surface import (
    SurfaceMap,
    SurfaceSettings,
    extract_surface,
    noise_threshold,
)
from server.geometry.transforms import FloatArray

__all__ = [  # Plane and SegmentationParams: part of this module's interface
    "Plane",
    "Segmentation",
    "SegmentationParams",
    "binary_opening",
    "detect_surface",
    "median_filter",
    "segment",
    "surface_settings",
]

BoolArray = npt.NDArray[np.bool_]
#: Depth given to missing pixels in the median: a window mostly over holes is an outlier.
_MISSING_DEPTH_MM = 1.0e6


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """The sample's part of a surface map."""

    mask: BoolArray
    """(nx, ny) kept A-scans."""
    points_mm: FloatArray
    """(n, 3) kept surface points in the ``oct`` frame."""
    ij: npt.NDArray[np.intp]
    """(n, 2) their grid indices."""
    platform: Plane | None
    """The refined (or fitted) platform plane; None where none was known or found."""
    touches_fov_border: bool
    """The kept mask touches the grid's border or the top of the depth range: the cloud is
    cut off there and its centroid biased."""
    n_components: int
    """Components kept."""
    timings_s: dict[str, float]
    detail_mask: BoolArray | None = None
    """``mask`` with the thin parts the opening took off the kept components put back (legs,
    antennae): flickering, they unsettle PCA, but ICP's robust fit gains from the detail."""
    detail_points_mm: FloatArray | None = None
    """(m, 3) the points of ``detail_mask``."""

    @property
    def n_points(self) -> int:
        return len(self.points_mm)


def detect_surface(
    volume_data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    voxel_size_um: tuple[float, float, float],
    *,
    params: SegmentationParams,
    previous_threshold: int | None = None,
) -> SurfaceMap:
    """The surface of a volume with these parameters: the threshold from its noise floor
    (or fixed), specular artefacts rejected. ``previous_threshold``: the one the last volume
    of the same series got; kept unless the floor moved by more than
    ``threshold_hysteresis`` (a floor read off one volume jitters by a few bytes, and a
    threshold that jitters moves the surface's onset with it, scan to scan)."""
    settings = surface_settings(
        volume_data, voxel_size_um, params=params, previous_threshold=previous_threshold
    )
    return extract_surface(volume_data, voxel_size_um, **settings)


def surface_settings(
    volume_data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    voxel_size_um: tuple[float, float, float],
    *,
    params: SegmentationParams,
    previous_threshold: int | None = None,
) -> SurfaceSettings:
    """``extract_surface``'s keyword arguments for this volume and these parameters (the
    threshold read off its noise floor): ``detect_surface``'s, and those an A-scan detected
    again (``background.redetect``) must be read with."""
    threshold = params.threshold
    strong = params.strong_threshold
    depth = params.surface_depth if voxel_size_um[2] <= params.peak_max_voxel_um else "crossing"
    if params.adaptive_threshold:
        k = params.noise_threshold_k if depth == "peak" else params.crossing_threshold_k
        threshold, _ = noise_threshold(volume_data, k=k)
        if (
            previous_threshold is not None
            and abs(threshold - previous_threshold) <= params.threshold_hysteresis
        ):
            threshold = previous_threshold
        if strong is not None and strong <= threshold:  # the floor rose past it: run only
            strong = None
    return SurfaceSettings(
        threshold=threshold,
        run_length=params.run_length,
        strong_threshold=strong,
        saturated_samples=params.saturated_samples,
        streak_fraction=params.streak_fraction,
        depth=depth,
        clipped_depth=params.clipped_depth,
    )


def segment(
    surface_map: SurfaceMap,
    *,
    params: SegmentationParams,
    platform_plane_hint: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    on_platform: Callable[[Plane | None], object] | None = None,
) -> Segmentation:
    """Keep the sample's surface points. ``platform_plane_hint``: (a point, a unit normal)
    of the platform's top in the ``oct`` frame, either sign of the normal. ``on_platform``:
    called with the platform (``Segmentation.platform``) as soon as it is known, before the
    debris' steps (the pipeline starts the plate's reading beside them)."""
    timings: dict[str, float] = {}
    t = time.perf_counter()
    fast = implementation.segmentation_is_fast()
    depth, keep = _without_outliers(surface_map, params, fast=fast)
    t = _lap(timings, "median", t)

    x_mm, y_mm = surface_map.xy_mm()
    grid = DepthGrid(x_mm, y_mm, depth)
    plane = _platform(grid, keep, params, hint=platform_plane_hint)
    if plane is not None:
        keep &= grid.height(plane) >= params.platform_margin_mm
    if on_platform is not None:
        on_platform(plane)
    t = _lap(timings, "platform", t)

    iterations = _opening_iterations(surface_map.voxel_size_um, params)
    before_opening = keep
    keep, n_kept = _components_kept(
        _opened(keep, iterations, params), surface_map.voxel_size_um, params, fast=fast
    )
    t = _lap(timings, "components", t)

    points, ij = surface_map.points(keep)
    detail_mask, detail_points = keep, points
    if iterations > 0:  # reconstruction within the opening's reach of what was kept
        detail_mask = before_opening & _dilated(keep, iterations + 1, fast=fast)
        detail_points, _ = surface_map.points(detail_mask)
    cut_off = _cut_off(
        keep,
        surface_map.k_index,
        top_margin_vox=surface_map.first_sample + params.top_margin_vox,
    )
    _lap(timings, "points", t)
    return Segmentation(
        mask=keep,
        points_mm=points,
        ij=ij,
        platform=plane,
        touches_fov_border=cut_off,
        n_components=n_kept,
        timings_s=timings,
        detail_mask=detail_mask,
        detail_points_mm=detail_points,
    )


def _without_outliers(
    surface_map: SurfaceMap, params: SegmentationParams, *, fast: bool
) -> tuple[npt.NDArray[np.float32], BoolArray]:
    """Step 1, the speckle outliers: the depth image (float32; missing pixels far off) and
    the A-scans kept, those whose depth stays within the tolerance of its local median."""
    valid = surface_map.valid
    # float32 is plenty for a depth (nm) and halves the filter's memory traffic.
    if fast:
        depth = segmentation_fast.depth_image(surface_map.depth_mm, valid, _MISSING_DEPTH_MM)
    else:
        depth = surface_map.depth_mm.astype(np.float32)  # in place: see surface.extract_surface
        np.copyto(depth, np.float32(_MISSING_DEPTH_MM), where=~valid)
    if fast and params.median_window_px == 3:  # one pass, no median image
        keep = segmentation_fast.median_keep(depth, valid, params.outlier_tolerance_mm)
    else:
        med = median_filter(depth, params.median_window_px)
        keep = valid & (np.abs(depth - med) <= params.outlier_tolerance_mm)
    return depth, keep


def _platform(
    grid: DepthGrid,
    keep: BoolArray,
    params: SegmentationParams,
    *,
    hint: tuple[npt.ArrayLike, npt.ArrayLike] | None,
) -> Plane | None:
    """Step 2, the sample holder: the hinted plane refined, or without a hint the plane
    RANSAC finds (None: none found, or too few points)."""
    if hint is not None:
        return refine_plane(
            grid,
            keep,
            Plane.oriented(*hint),
            search_mm=params.plane_search_mm,
            min_band_mm=params.plane_tolerance_mm,
        )
    if keep.sum() >= 3:
        return fit_platform_plane(
            grid,
            keep,
            tolerance_mm=params.plane_tolerance_mm,
            min_fraction=params.plane_min_fraction,
        )
    return None


def _opening_iterations(
    voxel_size_um: tuple[float, float, float], params: SegmentationParams
) -> int:
    """The opening's 3x3 steps that remove structures narrower than ``opening_um``."""
    pitch_um = 500.0 * (voxel_size_um[0] / 1000.0 + voxel_size_um[1] / 1000.0)
    return max(0, round((params.opening_um / pitch_um - 1.0) / 2.0))


def _opened(keep: BoolArray, iterations: int, params: SegmentationParams) -> BoolArray:
    """Step 3a, the thin structures: the mask opened ``iterations`` times, judged by its
    shape with its pin-holes closed (A-scans a dark speckle or the median left without a
    point: open, they erode a body into parts that come and go from scan to scan). Only
    A-scans with a point are kept."""
    if iterations <= 0:
        return keep
    shape = keep
    for _ in range(params.close_holes_px):
        shape = _box3(_box3(shape, erode=False), erode=True)
    return binary_opening(shape | keep, iterations) & keep


def _components_kept(
    keep: BoolArray,
    voxel_size_um: tuple[float, float, float],
    params: SegmentationParams,
    *,
    fast: bool,
) -> tuple[BoolArray, int]:
    """Step 3b, the debris: the mask's 8-connected components of at least
    ``min_component_mm2`` and ``keep_fraction`` of the largest, and how many there are."""
    if fast:  # the sizes counted while labelling, the selection without a fancy index
        labels, all_sizes = segmentation_fast.label8_sizes(keep)
        n = len(all_sizes) - 1
    else:
        labels, n = ndimage.label(keep, structure=np.ones((3, 3), bool))
        all_sizes = np.bincount(labels.ravel(), minlength=n + 1)
    if n <= 0:
        return keep, 0
    dx_mm, dy_mm = voxel_size_um[0] / 1000.0, voxel_size_um[1] / 1000.0
    sizes = all_sizes[1:]
    min_px = max(params.min_component_mm2 / (dx_mm * dy_mm), params.keep_fraction * sizes.max())
    good = np.concatenate([[False], sizes >= min_px])
    kept = segmentation_fast.select_labels(labels, good) if fast else good[labels]
    return kept, int(good.sum())


def _dilated(mask: BoolArray, iterations: int, *, fast: bool) -> BoolArray:
    """The mask dilated by a cross ``iterations`` times (scipy's default structure)."""
    if fast:
        return segmentation_fast.dilate_cross(mask, iterations)
    return ndimage.binary_dilation(mask, iterations=iterations)


def _cut_off(keep: BoolArray, k_index: npt.NDArray[np.int32], *, top_margin_vox: int) -> bool:
    """The kept mask touches the grid's border or the top of the depth range."""
    border = bool(keep[0].any() or keep[-1].any() or keep[:, 0].any() or keep[:, -1].any())
    top = bool(np.any(k_index[keep] <= top_margin_vox))
    return border or top


def _lap(timings: dict[str, float], name: str, t0: float) -> float:
    now = time.perf_counter()
    timings[name] = now - t0
    return now


# -- median filter --------------------------------------------------------------------------
def median_filter(image: npt.NDArray[np.floating], size: int) -> npt.NDArray[np.floating]:
    """Median over a size x size window (edges: nearest). 3 x 3 uses a sorting network."""
    if size == 1:
        return image
    if size != 3:
        return ndimage.median_filter(image, size=size, mode="nearest")
    p = np.pad(image, 1, mode="edge")
    nx, ny = image.shape
    return _median9([p[a : a + nx, b : b + ny] for a in range(3) for b in range(3)])


def _median9(v: list[npt.NDArray[np.floating]]) -> npt.NDArray[np.floating]:
    """Median of 9 arrays, elementwise (the 19-exchange network of Paeth's opt_med9)."""
    # Copies: the exchanges write in place, and a one-row image's windows are contiguous
    # views of the same padded row (``ascontiguousarray`` kept them: they overwrote each other).
    v = [np.array(a, order="C") for a in v]

    def s(a: int, b: int) -> None:
        lo = np.minimum(v[a], v[b])
        np.maximum(v[a], v[b], out=v[b])
        v[a] = lo

    for a, b in (
        (1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8),
        (0, 3), (5, 8), (4, 7), (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2),
    ):  # fmt: skip
        s(a, b)
    return v[4]


def _box3(mask: BoolArray, *, erode: bool) -> BoolArray:
    """3x3 erosion (AND) or dilation (OR), separably; the grid's edge is replicated, so an
    erosion does not eat a mask that touches the border (that is flagged, not hidden)."""
    if implementation.segmentation_is_fast():
        return segmentation_fast.box3(mask, erode=erode)
    op = np.logical_and if erode else np.logical_or
    p = np.pad(mask, 1, mode="edge")
    rows = op(op(p[:-2], p[1:-1]), p[2:])
    return op(op(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:])


def binary_opening(mask: BoolArray, iterations: int = 1) -> BoolArray:
    """Opening by a 3x3 square, ``iterations`` times eroded then dilated (as scipy's, about
    20x faster on these grids)."""
    out = mask
    for _ in range(iterations):
        out = _box3(out, erode=True)
    for _ in range(iterations):
        out = _box3(out, erode=False)
    return out
