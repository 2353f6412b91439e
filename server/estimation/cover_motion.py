"""The table's axial motion during the C-scan read off a cover's face where the plate is not
seen (issue 21): under a liquid the optical delay (n - 1)·h pushes the platform's plate
beyond the range (the ant under 2 mm of water: the plate 0.66 mm deeper, past the range's
3.5 mm), so ``plate_motion`` reads nothing and the ant's weakly held roll takes the
vibration (test 14 of the artefacts set: 0.04-0.20° off under 1 µm rms).

A liquid's surface or a coverslip is flat, rigid with the platform (the dish or the glass
rides on it: a few µm at 10-25 Hz move a dish of water as one body, its surface staying
level) and every A-scan's first return: each B-scan's depth of the face beyond the face's own
plane is how far the view moved along the beam then, read as the plate is
(``plate_motion.read_plate_motion``: the plane fitted to the face's A-scans, each B-scan's
mean of a few hundred of them, less the offsets' linear part). A face that clips the camera
is read where its clipped run lies (``extract_surface``'s ``clipped_depth``), its unclipped
A-scans at their own level (``plate_motion``'s levels: each A-scan against its own).

What lies beneath the face was corrected for the refraction about the face's fixed plane
(``interfaces.corrected_depths``): the whole view moved by d, a point beneath a liquid's
surface is seen d deeper and corrected to d / n deeper (the correction scales depths beneath
the face by 1 / n), so d / n is taken off there; beneath a glass plate (moved up by a
fixed amount) and above the face, d.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.estimation import interfaces
from server.estimation.artefacts import ArtefactReport, InterfaceKind
from server.estimation.plate_motion import PlateMotion, read_plate_motion
from server.estimation.platform_plane import Plane
from server.estimation.segmentation import Segmentation
from server.estimation.surface import SurfaceMap

__all__ = ["CoverMotion", "read_cover_motion", "shifted_by_cover"]

F64 = npt.NDArray[np.float64]

#: The face found again lies within this of the reported one at the field's centre (mm).
_SAME_FACE_MM = interfaces.TOLERANCE_MM


@dataclasses.dataclass(frozen=True)
class CoverMotion:
    """Each B-scan's axial offset read off a cover's face."""

    motion: PlateMotion
    """The face's offsets per B-scan (as seen: the whole view's motion)."""
    kind: InterfaceKind
    face: Plane
    """The face's plane as seen (the refraction correction's)."""
    beneath_scale: float
    """The share of an offset left beneath the face once corrected for the refraction
    (1 / n under a liquid, 1 under a glass plate)."""


def read_cover_motion(
    faced: SurfaceMap | None, report: ArtefactReport | None
) -> CoverMotion | None:
    """The motion read off the cover ``report`` found and corrected for (a liquid's surface,
    a coverslip), on ``faced``: the first returns it was found on (``Defended.faced``). None
    without such a cover or where its face does not read (too few B-scans see it)."""
    if faced is None or report is None:
        return None
    cover = next(
        (i for i in report.interfaces if i.kind in ("liquid", "coverslip") and i.corrected), None
    )
    if cover is None:
        return None
    fit = interfaces.find_plane(faced)  # the same search as ``defences``': the same face
    if fit is None or abs(fit.depth_at_centre_mm(faced) - cover.depth_mm) > _SAME_FACE_MM:
        return None
    motion = read_plate_motion(faced, fit.plane)
    if motion is None:
        return None
    scale = 1.0 / interfaces.N_WATER if cover.kind == "liquid" else 1.0
    return CoverMotion(motion=motion, kind=cover.kind, face=fit.plane, beneath_scale=scale)


def shifted_by_cover(
    seg: Segmentation, surface: SurfaceMap, cover: CoverMotion
) -> tuple[SurfaceMap, Segmentation]:
    """``surface`` (corrected for the refraction) and ``seg``'s points, each A-scan moved back
    by its B-scan's offset: ``beneath_scale`` of it beneath the face, all of it above."""
    off = _offset_map(surface, cover)
    depth = surface.depth_mm - off
    points = seg.points_mm.copy()
    points[:, 2] -= off[seg.ij[:, 0], seg.ij[:, 1]]
    detail = seg.detail_points_mm
    if detail is not None and seg.detail_mask is not None:
        # ``SurfaceMap.points``' row-major order of the valid A-scans of the mask.
        i, j = np.nonzero(seg.detail_mask & surface.valid)
        detail = detail.copy()
        detail[:, 2] -= off[i, j]
    seg = dataclasses.replace(seg, points_mm=points, detail_points_mm=detail)
    return dataclasses.replace(surface, depth_mm=depth), seg


def _offset_map(surface: SurfaceMap, cover: CoverMotion) -> F64:
    """(nx, ny) each A-scan's offset to take off (``shifted_by_cover``)."""
    zf = interfaces.depth_map(surface, cover.face)
    with np.errstate(invalid="ignore"):
        beneath = surface.depth_mm > zf + interfaces.TOLERANCE_MM
    scale = np.where(beneath, cover.beneath_scale, 1.0)
    return scale * cover.motion.offsets_mm[None, :]
