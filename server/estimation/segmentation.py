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
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.estimation import implementation
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.platform_plane import (  # Plane: part of this module's interface
    DepthGrid,
    Plane,
    fit_platform_plane,
    refine_plane,
)
from server.estimation.surface import (
    DepthMode,
    SurfaceMap,
    extract_surface,
    noise_threshold,
)
from server.geometry.transforms import FloatArray

BoolArray = npt.NDArray[np.bool_]
#: Depth given to missing pixels in the median: a window mostly over holes is an outlier.
_MISSING_DEPTH_MM = 1.0e6


@dataclasses.dataclass(frozen=True)
class SegmentationParams:
    """Surface and segmentation parameters of one sample type, stored with the reference."""

    threshold: int = 90
    """Surface threshold with ``adaptive_threshold`` off, in the volume's (log-compressed)
    intensity units: above the noise's upper tail (~60-75) at the nominal floor, below the
    weakest surface worth keeping. A fixed byte breaks once the noise floor rises (at 10x the
    noise power), and a session's floor moves it by ±6 dB (mode 15-57 at ``rig``)."""
    adaptive_threshold: bool = True
    """Set the threshold from each volume's own noise floor: its histogram's mode plus
    ``noise_threshold_k`` times its lower spread (``surface.noise_threshold``), held within a
    run by ``threshold_hysteresis``. Measured at ``rig``, the paper's trials over 6 seeds, the
    follow-up in another session than its reference (half preset, fast): 59/60 converged, 4
    of them over 0.05° (fixed 90: 58/60, 3), none FALSE either way."""
    noise_threshold_k: float = 2.5
    """Spreads above the noise's mode (one spread is ~4.2 dB of speckle-like noise): a sample
    of noise passes 2.5 with a probability of ~1.4e-5, two in a row (``run_length``) ~2e-10,
    ~0.03 false surfaces per full volume; at 2.0 they rose to 20-280 per full volume
    (measured). Higher costs the dim surfaces: at 3.5 (~15 dB over the floor's mean) the
    ant's estimate jumped in coarse scans (54/60 on the trials above)."""
    crossing_threshold_k: float = 3.5
    """``noise_threshold_k`` where the depth is the threshold crossing (``surface_depth``
    ``crossing``, or ``peak`` on a depth grid coarser than ``peak_max_voxel_um``): the crossing
    is read at the threshold, so it needs the threshold well over the noise (3.5 spreads sit
    where the fixed 90 does at the nominal floor). Measured at ``ideal``, quarter preset, a
    still fly: its rotation scattered by 0.020° about z at 2.5 spreads, 0.011° at 3.5, against
    a 0.02° tolerance. A peak's depth does not move with the threshold."""
    threshold_hysteresis: int = 4
    """Within a series of volumes (a servo run), the threshold changes only when the floor's
    moves it by more than this (bytes; ~1 dB, while a session's floor moves by up to ±6 dB)."""
    saturated_samples: int = 2
    """An A-scan with this many saturated samples in its surface peak gives no point (a
    specular reflection: its depth is unreliable, streaks go with it); 0 keeps them."""
    streak_fraction: float | None = 0.5
    """An A-scan above the threshold over more than this share of its depth is a vertical
    streak (SD-OCT's specular artefact) and gives no point; None keeps them."""
    surface_depth: DepthMode = "peak"
    """``peak``: each A-scan's depth is its surface peak's (a parabola through the peak in
    the log-compressed bytes), which neither the surface's speckled brightness nor the
    threshold moves; ``crossing``: the threshold crossing (the paper's threshold tool), which
    sits 1-2 PSF widths above the peak by an amount that follows both (at ``rig`` realism the
    two differ by 0.8 µm rms per A-scan on the fly, and the crossing's offset moves with the
    session's brightness and the threshold)."""
    peak_max_voxel_um: float = 8.0
    """``peak`` needs the axial PSF sampled (the half and full presets' 6.9 and 3.5 µm): on a
    coarser depth grid (the quarter preset's 13.8 µm) a peak's neighbours lie 20 dB down, in
    the bulk's speckle, and the crossing is used (measured: the branch's rotation estimate at
    the quarter preset scattered by 0.03° with the peak, converged within 0.02° with it)."""
    clipped_depth: bool = True
    """A saturated A-scan (a smooth surface facing the beam: its streak rejected as a surface)
    keeps its point at the centre of its clipped surface peak's run of top values. Without
    it, the fly's wings (flat chitin, ~37 % of its visible surface at the paper's first pose)
    give no points at all and the cloud shrinks to the body (measured at ``rig``, half
    preset: 358 points instead of 1388)."""
    run_length: int = 2
    """Consecutive samples above ``threshold`` that make a surface (speckle robustness; a
    thin return such as the platform's spans only ~2 samples at the coarse presets)."""
    strong_threshold: int | None = 200
    """One sample above this is a surface too (thin, strong returns such as the platform)."""
    median_window_px: int = 3
    """Window of the outlier median filter (odd; 3 uses the fast sorting network)."""
    outlier_tolerance_mm: float = 0.05
    """A pixel whose depth leaves its local median by more is a speckle outlier."""
    platform_margin_mm: float = 0.1
    """Points less than this above the platform's plane (and all below it) are removed: the
    plate, dust and fibres lying on it, tape (~60 µm proud of it)."""
    plane_search_mm: float = 0.5
    """Half-width of the band around the hinted plane whose points refine it."""
    plane_tolerance_mm: float = 0.02
    """Smallest trimming band of the plane fit, and RANSAC's inlier distance."""
    plane_min_fraction: float = 0.2
    """Without a hint: a plane is the holder only if it holds this share of the points."""
    opening_um: float = 160.0
    """Structures of the kept mask narrower than about this go (a binary opening by a square
    of this side, in whole pixels): fibres, bridges, and thin parts such as an insect's legs,
    whose visibility changes from scan to scan and would bias the PCA (~3° on the fly)."""
    close_holes_px: int = 1
    """Closings (3x3) of the mask before the opening judges its shape: pin-holes of one or
    two A-scans (a dark speckle at ``rig`` realism) no longer split a body (the ant's head,
    thorax and abdomen came and went from scan to scan: its static pose scattered by 2°)."""
    min_component_mm2: float = 0.01
    """Components smaller than this are debris."""
    keep_fraction: float = 0.2
    """Components of at least this fraction of the largest are kept (a sample in parts)."""
    top_margin_vox: int = 1
    """A kept surface this close to the top of the depth range counts as cut off there."""

    def __post_init__(self) -> None:
        if self.median_window_px < 1 or self.median_window_px % 2 == 0:
            raise ValueError("median_window_px must be an odd number >= 1")
        if self.run_length < 1:
            raise ValueError("run_length must be >= 1")
        if self.strong_threshold is not None and self.strong_threshold <= self.threshold:
            raise ValueError("strong_threshold must exceed threshold")
        if not 0.0 < self.keep_fraction <= 1.0:
            raise ValueError("keep_fraction must be in (0, 1]")
        if self.streak_fraction is not None and not 0.0 < self.streak_fraction <= 1.0:
            raise ValueError("streak_fraction must be in (0, 1]")
        if self.noise_threshold_k <= 0.0:
            raise ValueError("noise_threshold_k must be positive")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (stored with the reference biopsy)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SegmentationParams:
        """Inverse of ``to_dict``; unknown keys are an error (a typo would go unnoticed)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown segmentation parameters: {', '.join(sorted(unknown))}")
        return cls(**data)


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
    return extract_surface(
        volume_data,
        voxel_size_um,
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
) -> Segmentation:
    """Keep the sample's surface points. ``platform_plane_hint``: (a point, a unit normal)
    of the platform's top in the ``oct`` frame, either sign of the normal."""
    timings: dict[str, float] = {}
    t = time.perf_counter()
    fast = implementation.segmentation_is_fast()
    valid = surface_map.valid
    dx_mm, dy_mm = (s / 1000.0 for s in surface_map.voxel_size_um[:2])
    x_mm, y_mm = surface_map.xy_mm()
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
    t = _lap(timings, "median", t)

    grid = DepthGrid(x_mm, y_mm, depth)
    plane: Plane | None = None
    if platform_plane_hint is not None:
        plane = refine_plane(
            grid,
            keep,
            Plane.oriented(*platform_plane_hint),
            search_mm=params.plane_search_mm,
            min_band_mm=params.plane_tolerance_mm,
        )
    elif keep.sum() >= 3:
        plane = fit_platform_plane(
            grid,
            keep,
            tolerance_mm=params.plane_tolerance_mm,
            min_fraction=params.plane_min_fraction,
        )
    if plane is not None:
        keep &= grid.height(plane) >= params.platform_margin_mm
    t = _lap(timings, "platform", t)

    pitch_um = 500.0 * (dx_mm + dy_mm)
    opening_iterations = max(0, round((params.opening_um / pitch_um - 1.0) / 2.0))
    before_opening = keep
    if opening_iterations > 0:
        # The opening judges the mask's shape with its pin-holes closed (A-scans a dark
        # speckle or the median left without a point): open, they erode a body into parts
        # that come and go from scan to scan. Only A-scans with a point are kept.
        shape = keep
        for _ in range(params.close_holes_px):
            shape = _box3(_box3(shape, erode=False), erode=True)
        keep = binary_opening(shape | keep, opening_iterations) & keep
    if fast:  # the sizes counted while labelling, the selection without a fancy index
        labels, all_sizes = segmentation_fast.label8_sizes(keep)
        n = len(all_sizes) - 1
    else:
        labels, n = ndimage.label(keep, structure=np.ones((3, 3), bool))
        all_sizes = np.bincount(labels.ravel(), minlength=n + 1)
    n_kept = 0
    if n > 0:
        sizes = all_sizes[1:]
        min_px = max(params.min_component_mm2 / (dx_mm * dy_mm), params.keep_fraction * sizes.max())
        good = np.concatenate([[False], sizes >= min_px])
        keep = segmentation_fast.select_labels(labels, good) if fast else good[labels]
        n_kept = int(good.sum())
    t = _lap(timings, "components", t)

    points, ij = surface_map.points(keep)
    detail_mask, detail_points = keep, points
    if opening_iterations > 0:  # reconstruction within the opening's reach of what was kept
        if fast:
            reach = segmentation_fast.dilate_cross(keep, opening_iterations + 1)
        else:
            reach = ndimage.binary_dilation(keep, iterations=opening_iterations + 1)
        detail_mask = before_opening & reach
        detail_points, _ = surface_map.points(detail_mask)
    border = bool(keep[0].any() or keep[-1].any() or keep[:, 0].any() or keep[:, -1].any())
    top = bool(np.any(surface_map.k_index[keep] <= params.top_margin_vox))
    _lap(timings, "points", t)
    return Segmentation(
        mask=keep,
        points_mm=points,
        ij=ij,
        platform=plane,
        touches_fov_border=border or top,
        n_components=n_kept,
        timings_s=timings,
        detail_mask=detail_mask,
        detail_points_mm=detail_points,
    )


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
