"""Step 3 of the defences (``defences``): a flat interface spanning the field
(``interfaces``). Over the sample (a coverslip, a liquid surface) its A-scans are detected again
beneath it and the depths corrected for its refraction; under it (a glass dish's bottom, above
the platform's predicted plane) it becomes the platform the segmentation removes."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.estimation import background, glass_floor, interfaces
from server.estimation.artefacts import Interface
from server.estimation.background import Samples
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap, SurfaceSettings

__all__ = ["FLOOR_MAX_MM", "PRECHECK_ABOVE_MM", "defend_interfaces"]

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


def defend_interfaces(
    surface: SurfaceMap,
    data: Samples,
    *,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
    hint: Plane | None,
) -> tuple[SurfaceMap, tuple[Interface, ...], Plane | None]:
    """Step 3: a cover looked beneath and corrected, or a floor found (module docstring):
    the surface, the interfaces found and a glass floor's plane for the platform."""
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
    return _cover(
        surface,
        data,
        fit,
        pierced=pierced,
        required=hint is None,
        settings=settings,
        lines=lines,
        db_count=db_count,
    )


def _cover(
    surface: SurfaceMap,
    data: Samples,
    fit: interfaces.PlaneFit,
    *,
    pierced: bool,
    required: bool,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
) -> tuple[SurfaceMap, tuple[Interface, ...], Plane | None]:
    """The plane ``fit`` above the platform's predicted plane, a cover: a liquid's surface or
    a coverslip's top face (a dish's bottom where ``pierced`` and a second face is glass's),
    what lies beneath it detected again and corrected; ``required``: nearly nothing beneath
    it makes it the deepest surface, not a cover."""
    # Above the platform's predicted plane it is a cover whatever lies beneath (its faces,
    # facing the beam, may saturate and streak the A-scans there: no point, not the face).
    under = _beneath(surface, data, fit, settings, lines, db_count, required=required)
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
        plate = _plate(
            surface,
            under,
            data,
            faces=(fit, second),
            apart_mm=apart,
            settings=settings,
            lines=lines,
            db_count=db_count,
        )
        if plate is not None:
            return plate
    fixed = interfaces.corrected_depths(under, kind="liquid", first=fit.plane)
    face = fit.interface(surface, "liquid", refractive_index=interfaces.N_WATER, corrected=True)
    return fixed, (_blanking(face, surface, fixed, fit, data),), None


def _plate(
    surface: SurfaceMap,
    under: SurfaceMap,
    data: Samples,
    *,
    faces: tuple[interfaces.PlaneFit, interfaces.PlaneFit],
    apart_mm: float,
    settings: SurfaceSettings,
    lines: list[background.FixedLine],
    db_count: float | None,
) -> tuple[SurfaceMap, tuple[Interface, ...], None] | None:
    """A coverslip: its two parallel ``faces`` ``apart_mm`` apart as seen, what lies beneath
    the bottom one (``under``: beneath the top) detected again and corrected for the glass;
    None: nothing beneath the bottom face (the liquid's reading stands)."""
    fit, second = faces
    under2 = _beneath(under, data, second, settings, lines, db_count, required=False)
    if under2 is None:
        return None
    under2 = _without_ghost(under2, data, second, apart_mm, settings, lines, db_count)
    fixed = interfaces.corrected_depths(
        under2, kind="coverslip", first=fit.plane, second=second.plane
    )
    face = fit.interface(
        surface,
        "coverslip",
        refractive_index=interfaces.N_GLASS,
        thickness_mm=apart_mm / interfaces.N_GLASS,
        corrected=True,
    )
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
