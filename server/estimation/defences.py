"""The pipeline a real rig needs between the surface step and the segmentation (issue 21,
point 2), in order:

1. the zero-delay region masked off, and fixed lines subtracted (``background``): the
   A-scans whose first return lay there are detected again beneath the mask, the lines taken
   off their samples;
2. the mirror image of structure above zero delay rejected: A-scans that still had a return
   inside the mask after the lines (a coherent patch, not a line across the field: the sample
   reaches above the top of the range) give no point, and the cloud counts as cut off there;
3. a flat interface spanning the field (``interfaces``): over the sample (a coverslip, a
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

from server.estimation import background, glass_floor, implementation, interfaces, motion
from server.estimation.artefacts import ArtefactReport, Interface
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap, SurfaceSettings

__all__ = ["MIRROR_MIN_MM2", "PRECHECK_ABOVE_MM", "Defended", "defend"]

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
#: An interface over the sample lies this far above the platform's predicted plane at least
#: (the hint is off by ~0.2 mm): under ``interfaces.MIN_SHARE`` of the A-scans that high,
#: no interface is looked for.
PRECHECK_ABOVE_MM = 0.25

#: A floor (a glass dish's bottom, a 1 mm slide) lies at most this far above the platform's
#: predicted plane (the hint is off by ~0.2 mm): a plane higher with the sample above it in
#: places is a liquid's surface the sample breaks through.
FLOOR_MAX_MM = 1.2

#: A cover has returns beneath it in at least this share of its A-scans (the sample, a few %
#: of the field; noise alone ~1e-7): the deepest surface (the platform) has none.
_MIN_BENEATH = 0.005

Samples = npt.NDArray[np.uint8] | npt.NDArray[np.uint16]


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
    mirror_share = 0.0
    fold = _fold(patches, surface, volume_data, db_count=db_count)
    if fold is not None:
        surface = _without(surface, fold)
        mirror_share = _share(fold)
    faced = surface
    surface, found, floor = _interfaces(surface, volume_data, settings, lines, db_count, hint)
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


def _high_share(surface: SurfaceMap, hint: Plane) -> float:
    """The share of the grid's A-scans whose return lies ``PRECHECK_ABOVE_MM`` above the
    hinted platform (a regular subsample)."""
    nx, ny = surface.shape
    step = max(1, (nx * ny) // 4096)
    flat = np.arange(0, nx * ny, step)
    depth = surface.depth_mm.reshape(-1)[flat]
    x, y = surface.xy_mm()
    i, j = np.divmod(flat, ny)
    zp = interfaces.plane_depth_mm(hint, x[i], y[j])
    return float(np.count_nonzero(depth < zp - PRECHECK_ABOVE_MM)) / len(flat)


def _interfaces(
    surface: SurfaceMap,
    data: Samples,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
    hint: Plane | None,
) -> tuple[SurfaceMap, tuple[Interface, ...], Plane | None]:
    """Step 3: a cover looked beneath and corrected, or a floor found (module docstring)."""
    if hint is not None and _high_share(surface, hint) < 0.5:
        # Nothing spans the field above the platform: the clean path, or a glass floor that
        # does not face the beam (its top's weak return in part of the field).
        floor = glass_floor.find_floor(surface, hint)
        if floor is None:
            return surface, (), None
        return surface, (floor.interface(surface),), floor.top
    fit = interfaces.find_plane(surface)
    if fit is None:
        return surface, (), None
    if hint is not None and _height_above(fit.plane, hint, surface) < PRECHECK_ABOVE_MM:
        return surface, (), None  # the platform itself
    # The sample above it: a floor, unless it lies too high over the platform for one: then a
    # liquid's surface the sample breaks through (a fly immersed to 2 mm reaches 2.6 mm up).
    pierced = fit.above > interfaces.MAX_ABOVE
    if pierced and (hint is None or _height_above(fit.plane, hint, surface) < FLOOR_MAX_MM):
        return surface, (fit.interface(surface, "dish"),), fit.plane
    # Above the platform's predicted plane it is a cover whatever lies beneath (its faces,
    # facing the beam, may saturate and streak the A-scans there: no point, not the face).
    under = _beneath(surface, data, fit, settings, lines, db_count, required=hint is None)
    if under is None:
        return surface, (), None  # nothing beneath: the deepest surface, not a cover
    # (Beneath a liquid the platform may lie beyond the range: 1.33 x its depth below it.)
    second = interfaces.find_plane(under, below_mm=interfaces.depth_map(under, fit.plane))
    apart = (
        None if second is None else second.depth_at_centre_mm(under) - fit.depth_at_centre_mm(under)
    )
    if second is not None and apart is not None and _harmonic(fit, apart, under):
        # The face's harmonic ghost (its clipped fringes) at twice its depth, not a glass's
        # second face: what lies beneath it there is found again; one face, a liquid's.
        under = _beneath(under, data, second, settings, lines, db_count, required=False) or under
    elif (
        second is not None
        and apart is not None
        and 0.0 < apart <= interfaces.PLATE_MAX_MM
        and interfaces.parallel(fit.plane, second.plane)
        and second.above <= fit.share  # nothing between the faces but glass
    ):
        if pierced:  # no sample breaks through glass: the floor it was taken for so far
            return surface, (fit.interface(surface, "dish"),), fit.plane
        under2 = _beneath(under, data, second, settings, lines, db_count, required=False)
        if under2 is not None:
            under2 = _without_ghost(under2, data, second, apart, settings, lines, db_count)
            fixed = interfaces.corrected_depths(
                under2, kind="coverslip", first=fit.plane, second=second.plane
            )
            face = fit.interface(
                surface,
                "coverslip",
                refractive_index=interfaces.N_GLASS,
                thickness_mm=apart / interfaces.N_GLASS,
                corrected=True,
            )
            return fixed, (_blanking(face, surface, fixed, fit, data),), None
    fixed = interfaces.corrected_depths(under, kind="liquid", first=fit.plane)
    face = fit.interface(surface, "liquid", refractive_index=interfaces.N_WATER, corrected=True)
    return fixed, (_blanking(face, surface, fixed, fit, data),), None


def _blanking(
    face: Interface,
    surface: SurfaceMap,
    beneath: SurfaceMap,
    fit: interfaces.PlaneFit,
    data: Samples,
) -> Interface:
    """``face`` with the share of its A-scans whose face clipped the camera and of those with
    nothing found ``beneath`` it."""
    ascans, _ = interfaces.beneath(surface, fit)
    if len(ascans) == 0:
        return face
    top = np.iinfo(data.dtype).max
    saturated = float(np.mean(surface.intensity.reshape(-1)[ascans] >= top))
    blanked = float(np.mean(beneath.k_index.reshape(-1)[ascans] < 0))
    return dataclasses.replace(face, saturated=saturated, blanked=blanked)


def _without_ghost(
    surface: SurfaceMap,
    data: Samples,
    bottom: interfaces.PlaneFit,
    apart_mm: float,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
) -> SurfaceMap:
    """Beneath a glass plate's bottom face, its double bounce (the light reflected twice
    inside the glass, R² weaker: 39 dB over the floor for glass): a third face parallel to
    the others, as far (as seen) beneath the bottom face as that one lies beneath the top.
    Its A-scans are detected again beneath it (the sample lies under it there)."""
    ghost = interfaces.find_plane(surface, below_mm=interfaces.depth_map(surface, bottom.plane))
    if ghost is None or not interfaces.parallel(ghost.plane, bottom.plane):
        return surface
    spacing = ghost.depth_at_centre_mm(surface) - bottom.depth_at_centre_mm(surface)
    if abs(spacing - apart_mm) > 3 * interfaces.TOLERANCE_MM:
        return surface
    under = _beneath(surface, data, ghost, settings, lines, db_count, required=False)
    return surface if under is None else under


def _harmonic(first: interfaces.PlaneFit, apart_mm: float, surface: SurfaceMap) -> bool:
    """A plane ``apart_mm`` beneath ``first`` lies at twice its depth from zero delay: the
    harmonic ghost of a face that clipped the camera (``artefact_glare`` in the simulator;
    the fly under a level liquid 0.926 mm down: the ghost 0.926 mm beneath it, to 0.3 µm). A
    glass's bottom face lies 1.52 x its thickness beneath the top, wherever the top is: within
    one tolerance of this only by chance (a 0.15 mm coverslip 0.23 mm down)."""
    return abs(apart_mm - first.depth_at_centre_mm(surface)) <= interfaces.TOLERANCE_MM


def _height_above(plane: Plane, hint: Plane, surface: SurfaceMap) -> float:
    """How far ``plane`` lies above ``hint`` at the field's centre (mm)."""
    x, y = surface.xy_mm()
    xc, yc = float(x.mean()), float(y.mean())
    return float(interfaces.plane_depth_mm(hint, xc, yc) - interfaces.plane_depth_mm(plane, xc, yc))


def _beneath(
    surface: SurfaceMap,
    data: Samples,
    fit: interfaces.PlaneFit,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
    *,
    required: bool = True,
) -> SurfaceMap | None:
    """The A-scans on the plane detected again beneath it (None: ``required`` and nearly
    none finds anything there: the deepest surface, not a face)."""
    ascans, start_mm = interfaces.beneath(surface, fit)
    if len(ascans) == 0:
        return None
    dz_mm = surface.voxel_size_um[2] / 1000.0
    start = np.ceil(start_mm.reshape(-1)[ascans] / dz_mm).astype(np.intp)
    start = np.clip(start, surface.first_sample, surface.n_depth)
    under = background.redetect(
        surface, data, ascans, settings=settings, start=start, lines=lines, db_count=db_count
    )
    found = np.count_nonzero(under.k_index.reshape(-1)[ascans] >= 0)
    return under if found >= _MIN_BENEATH * len(ascans) or not required else None
