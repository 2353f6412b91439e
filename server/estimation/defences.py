"""The pipeline a real rig needs between the surface step and the segmentation (issue 21,
point 2), in order:

1. the zero-delay region masked off, and fixed lines subtracted (``background``): the
   A-scans whose first return lay there are detected again beneath the mask, the lines taken
   off their samples;
2. the mirror image of structure above zero delay rejected: A-scans that still had a return
   inside the mask after the lines (a coherent patch, not a line across the field: the sample
   reaches above the top of the range) give no point, and the cloud counts as cut off there;
3. a flat interface spanning the field (``interface_step``): over the sample (a coverslip, a
   liquid surface) its A-scans are detected again beneath it and the depths corrected for its
   refraction; under it (a glass dish's bottom, above the platform's predicted plane) it
   becomes the platform the segmentation removes;
4. the motion during the scan (``motion``): read, a rescan asked for a knock; ``pca+icp``
   corrects it per B-scan against the registered reference (``motion_fit``).

What was found goes into an ``ArtefactReport``. A clean volume pays for the lines' subsample
(~0.3 ms on a full volume), the interface's pre-check and the motion's profile (~0.5 ms).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.estimation import background, implementation, motion
from server.estimation.artefacts import ArtefactReport
from server.estimation.background import Samples
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.interface_step import defend_interfaces
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap, SurfaceSettings

__all__ = ["MIRROR_MIN_MM2", "Defended", "defend"]

#: A patch of returns inside the zero-delay mask of at least this area is a fold (smaller:
#: a weak line's or the noise's chance crossings).
MIRROR_MIN_MM2 = 0.05
#: A fold reaches the top of the range: its patch has returns in the first samples.
TOP_SAMPLES = 1
#: A fold's mirrored surface is this much brighter than the bulk that meets zero delay,
FOLD_PEAK_DB = 8.0
#: within this far beneath the top (the bulk's reach: a few hundred µm).
FOLD_REACH_UM = 300.0
#: … in at least this share of its A-scans at the top (the others: its surface meets zero
#: delay, mirror and image overlap there).
FOLD_MIN_SHARE = 0.3
#: A-scans next to a fold are rejected with it (its edge, where the folded bulk fades).
_MIRROR_MARGIN_PX = 2


@dataclasses.dataclass(frozen=True)
class Defended:
    """The surface with the artefacts dealt with."""

    surface: SurfaceMap
    report: ArtefactReport
    floor: Plane | None = None
    """A glass floor under the sample, for the segmentation's platform (None: the hint)."""
    faced: SurfaceMap | None = None
    """The first returns the interfaces were looked for on (a cover's face where one was
    found: ``cover_motion`` reads the table's motion off it)."""


def defend(
    surface: SurfaceMap,
    volume_data: Samples,
    *,
    settings: SurfaceSettings,
    db_count: float | None,
    hint: Plane | None,
) -> Defended:
    """``surface`` (``extract_surface``'s, with ``settings``) of ``volume_data`` with the
    artefacts dealt with (the module's steps); ``hint``: the platform's predicted plane."""
    dz_um = surface.voxel_size_um[2]
    k0 = background.mask_samples(dz_um)
    lines = background.find_lines(
        volume_data,
        threshold=settings["threshold"],
        dz_um=dz_um,
        db_count=db_count,
        first_sample=k0,
    )
    surface, patches = _beneath_lines(
        surface, volume_data, settings=settings, lines=lines, db_count=db_count, k0=k0
    )
    mirror_share = 0.0
    fold = _fold(patches, surface, volume_data, db_count=db_count)
    if fold is not None:
        surface = _without(surface, fold)
        mirror_share = _share(fold)
    faced = surface
    surface, found, floor = defend_interfaces(
        surface, volume_data, settings=settings, lines=lines, db_count=db_count, hint=hint
    )
    # The motion is only read here (a rescan for a knock, ``pca``'s report): the surface's
    # own reading confounds the sample's shape with motion where the sample fills the
    # B-scans; ``pca+icp`` reads it again against the reference and takes it off there
    # (``motion_fit``).
    seen, _ = motion.measure(surface)
    if seen is not None:
        seen = dataclasses.replace(seen, corrected=False)
    report = ArtefactReport(
        lines=tuple((ln.depth_mm, ln.db) for ln in lines),
        masked_um=k0 * dz_um,
        interfaces=found,
        mirror_share=mirror_share,
        motion=seen,
    )
    return Defended(surface=surface, report=report, floor=floor, faced=faced)


def _beneath_lines(
    surface: SurfaceMap,
    volume_data: Samples,
    *,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
    k0: int,
) -> tuple[SurfaceMap, npt.NDArray[np.bool_]]:
    """Step 1: the A-scans whose first return lay inside the zero-delay mask (its first
    ``k0`` samples) or on a fixed line detected again beneath it, with the coherent patches
    of structure inside the mask (left as they were: ``_fold`` looks at them)."""
    k = surface.k_index
    in_mask = (k >= 0) & (k < k0)
    patches, scattered = _in_mask(in_mask, surface)
    # Returns inside the mask: across the field (a DC line at zero delay) or scattered (a
    # weak one's chance crossings), searched again beneath it; coherent patches are
    # structure (a surface just below the top, a fold) and stay as they were.
    masked = scattered
    redo = masked.copy()
    for line in lines:
        redo |= (k >= line.first - 1) & (k < line.first + len(line.excess) + 1)
    if redo.any():
        surface = background.redetect(
            surface,
            volume_data,
            np.flatnonzero(redo),
            settings=settings,
            start=np.where(masked.reshape(-1)[redo.reshape(-1)], k0, 0),
            lines=lines,
            db_count=db_count,
        )
    if _share(masked) >= background.LINE_MIN_SHARE:  # a line there: nothing is seen in it
        surface = dataclasses.replace(surface, first_sample=k0)
    return surface, patches


def _share(mask: npt.NDArray[np.bool_]) -> float:
    """The share of ``mask`` that is True: ``mask.mean()``'s value (the same division of the
    same count) without its float sum (~50 µs on a full grid, against ~4)."""
    return np.count_nonzero(mask) / max(mask.size, 1)


def _in_mask(
    in_mask: npt.NDArray[np.bool_], surface: SurfaceMap
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """The returns inside the zero-delay mask split into coherent patches of at least
    ``MIRROR_MIN_MM2`` (structure) and the rest (a line's); all of them a line's where they
    span ``LINE_MIN_SHARE`` of the field."""
    none = np.zeros_like(in_mask)
    share = _share(in_mask)
    if share == 0.0 or share >= background.LINE_MIN_SHARE:
        return none, in_mask
    px_mm2 = surface.voxel_size_um[0] * surface.voxel_size_um[1] / 1e6
    if np.count_nonzero(in_mask) * px_mm2 < MIRROR_MIN_MM2:
        return none, in_mask  # too few for a patch: no labelling (0.8 ms on a full grid)
    fast = implementation.segmentation_is_fast()
    if fast:
        labels, sizes = segmentation_fast.label8_sizes(np.ascontiguousarray(in_mask))
    else:
        labels, n = ndimage.label(in_mask, structure=np.ones((3, 3), bool))
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
    good = np.concatenate([[False], sizes[1:] * px_mm2 >= MIRROR_MIN_MM2])
    patches = good[labels]
    return patches, in_mask & ~patches


def _fold(
    patches: npt.NDArray[np.bool_],
    surface: SurfaceMap,
    data: Samples,
    *,
    db_count: float | None,
) -> npt.NDArray[np.bool_] | None:
    """The A-scans of a fold about zero delay (None: none), widened by a margin: the patches
    of structure inside the mask that reach its very top (``TOP_SAMPLES``) and
    show (in ``FOLD_MIN_SHARE`` of them) a return ``FOLD_PEAK_DB`` brighter than the top's within
    ``FOLD_REACH_UM`` beneath it: structure above zero delay folds back mirrored, its surface
    (the brightest part) deeper than the bulk that meets zero delay; a sample merely cut off
    by the top of the range (the branch's tip at the quarter preset) decays from the top."""
    top = patches & (surface.k_index <= TOP_SAMPLES)
    px_mm2 = surface.voxel_size_um[0] * surface.voxel_size_um[1] / 1e6
    if np.count_nonzero(top) * px_mm2 < MIRROR_MIN_MM2 / 4 or db_count is None:
        return None
    idx = np.flatnonzero(top)
    nz = data.shape[2]
    rows = data.reshape(-1, nz)[idx]
    k0 = background.mask_samples(surface.voxel_size_um[2])
    reach = min(nz, k0 + max(1, round(FOLD_REACH_UM / surface.voxel_size_um[2])))
    top_level = rows[:, :k0].max(axis=1).astype(np.float64)
    deeper = rows[:, k0:reach].max(axis=1).astype(np.float64)
    folded = deeper >= top_level + FOLD_PEAK_DB / db_count
    # How deep the mirrored surface reaches: in the folded A-scans, the first sample that
    # bright (the real surface may lie deeper still, and brighter).
    bright = rows[folded, k0:reach] >= (top_level[folded] + FOLD_PEAK_DB / db_count)[:, None]
    mirror_k = k0 + bright.argmax(axis=1) if folded.any() else np.array([k0])
    if np.count_nonzero(folded) < FOLD_MIN_SHARE * len(idx):
        return None
    # Around it, the mirrored surface lies as deep as in the fold's own A-scans where the
    # bulk above it was too dim to meet zero delay: the returns that near the top, connected
    # to the fold, go with it (a real part there goes too: the cloud is cut off anyway).
    deepest_mm = (float(np.percentile(mirror_k, 90)) + 2.0) * surface.voxel_size_um[2] / 1000.0
    near_top = surface.valid & (surface.depth_mm < deepest_mm)
    grown = _connected_to(near_top | patches, patches & _dilated(top, 2 * _MIRROR_MARGIN_PX))
    return _dilated(grown, _MIRROR_MARGIN_PX)


def _connected_to(
    mask: npt.NDArray[np.bool_], seed: npt.NDArray[np.bool_]
) -> npt.NDArray[np.bool_]:
    """The 8-connected components of ``mask`` that hold a ``seed`` pixel."""
    labels, _ = ndimage.label(mask, structure=np.ones((3, 3), bool))
    hit = np.unique(labels[seed & mask])
    hit = hit[hit > 0]
    return np.isin(labels, hit)


def _dilated(mask: npt.NDArray[np.bool_], iterations: int) -> npt.NDArray[np.bool_]:
    if implementation.segmentation_is_fast():
        return segmentation_fast.dilate_cross(np.ascontiguousarray(mask), iterations)
    return ndimage.binary_dilation(mask, iterations=iterations)


def _without(surface: SurfaceMap, ascans: npt.NDArray[np.bool_]) -> SurfaceMap:
    """``surface`` with no point in ``ascans`` (rejected)."""
    k = surface.k_index.copy()
    depth = surface.depth_mm.copy()
    rej = np.zeros(surface.shape, np.bool_) if surface.rejected is None else surface.rejected.copy()
    k[ascans] = -1
    depth[ascans] = np.nan
    rej |= ascans
    return dataclasses.replace(surface, k_index=k, depth_mm=depth, rejected=rej)
