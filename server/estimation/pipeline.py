"""A volume's cloud (``PoseEstimator``'s first stages, and a reference's): the surface, the
artefacts dealt with (``defences``, issue 21), the segmentation, in the oct frame."""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import Future

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import Volume
from server.estimation import glass_floor
from server.estimation.artefacts import ArtefactReport
from server.estimation.background import db_per_count
from server.estimation.cover_motion import read_cover_motion, shifted_by_cover
from server.estimation.defences import defend
from server.estimation.plate_motion import (
    PlateMotion,
    read_plate_motion,
    shifted,
    shifted_segmentation,
)
from server.estimation.platform_plane import Plane
from server.estimation.platform_shift import platform_offset_um
from server.estimation.segmentation import (
    Segmentation,
    SegmentationParams,
    segment,
    surface_settings,
)
from server.estimation.surface import SurfaceMap, SurfaceSettings, extract_surface
from server.estimation.threads import beside
from server.geometry.transforms import FloatArray

__all__ = ["PlaneHint", "segment_volume"]

PlaneHint = tuple[npt.ArrayLike, npt.ArrayLike]
#: A fold (``defences``) this large against the cloud kept cuts the cloud off at the top.
_FOLD_CUTS_OFF = 0.2
#: Take the table's axial motion off each B-scan, read from the plate (``plate_motion``).
PLATE_MOTION = True


def segment_volume(
    volume: Volume,
    params: SegmentationParams,
    hint: PlaneHint | None,
    timings: dict[str, float] | None = None,
    previous_threshold: int | None = None,
) -> tuple[Segmentation, int | None, ArtefactReport | None, float | None]:
    """Surface extraction, the artefacts dealt with (``defences``), then segmentation
    (durations into ``timings``); the surface threshold used, what was found, and how much
    deeper the platform lay than ``hint`` puts it (µm, ``platform_shift``)."""
    t0 = time.perf_counter()
    settings = surface_settings(
        volume.data, volume.voxel_size_um, params=params, previous_threshold=previous_threshold
    )
    surface = extract_surface(volume.data, volume.voxel_size_um, **settings)
    origin = np.asarray(volume.origin_mm, dtype=np.float64)
    moved = bool(origin.any())  # a region of interest: its voxels count from its own corner
    if moved and hint is not None:
        hint = (np.asarray(hint[0], dtype=np.float64) - origin, hint[1])
    report = None
    faced = None
    if params.artefact_defences:
        surface, report, faced, hint = _defended(surface, volume, settings=settings, hint=hint)
    t1 = time.perf_counter()
    reading: list[Future[PlateMotion | None]] = []
    seg = segment(
        surface,
        params=params,
        platform_plane_hint=hint,
        on_platform=lambda plane: reading.append(_read_beside(surface, plane)),
    )
    if PLATE_MOTION:
        surface, seg, table_um = _motion_taken_off(
            surface, seg, reading[0], faced=faced, report=report
        )
        if report is not None and table_um is not None:  # what the bound weighs it by
            report = dataclasses.replace(report, table_um=table_um)
    if report is not None and report.mirror_share > _FOLD_CUTS_OFF * max(seg.mask.mean(), 1e-9):
        # A fold as large as a fifth of the cloud kept: the sample is cut off by the top of
        # the range (a few A-scans that reach it, the branch's tip at the quarter preset,
        # are the segmentation's business: its opening drops them).
        seg = dataclasses.replace(seg, touches_fov_border=True)
    offset_um, glass = platform_offset_um(
        surface,
        seg.platform,
        hint,
        seg.points_mm,
        report,
        data=volume.data,
        db_count=db_per_count(volume.metadata, volume.data.dtype),
    )
    if glass is not None and report is not None:  # a glass floor too weak to be an interface
        report = dataclasses.replace(report, interfaces=(*report.interfaces, glass))
    if moved:
        seg = _moved(seg, origin)
    if timings is not None:
        timings.update(surface=t1 - t0, segment=time.perf_counter() - t1)
    return seg, surface.threshold, report, offset_um


def _defended(
    surface: SurfaceMap, volume: Volume, *, settings: SurfaceSettings, hint: PlaneHint | None
) -> tuple[SurfaceMap, ArtefactReport, SurfaceMap | None, PlaneHint | None]:
    """``segment_volume``'s defences (``defences.defend``): the surface with the artefacts
    dealt with, what was found, the first returns a cover was looked for on, and the
    platform's hint (a glass floor's, where one was found: the platform the sample rests
    on)."""
    defended = defend(
        surface,
        volume.data,
        settings=settings,
        db_count=db_per_count(volume.metadata, volume.data.dtype),
        hint=None if hint is None else Plane.oriented(*hint),
    )
    surface = defended.surface
    if defended.floor is not None:
        surface = glass_floor.above(surface, defended.floor)
        hint = (defended.floor.point_mm, defended.floor.normal)
    return surface, defended.report, defended.faced, hint


def _motion_taken_off(
    surface: SurfaceMap,
    seg: Segmentation,
    reading: Future[PlateMotion | None],
    *,
    faced: SurfaceMap | None,
    report: ArtefactReport | None,
) -> tuple[SurfaceMap, Segmentation, float | None]:
    """The surface and segmentation with the table's motion taken off every B-scan, read off
    the plate (``reading``) or else off a cover's face; as they were where neither tells;
    and the plate's reading's rms (µm; None: no plate read)."""
    if (plate := reading.result()) is not None:
        # The table's motion read off the plate, taken off every B-scan (``plate_motion``):
        # sub-µm, so the segmentation's choices stand and only its depths move.
        surface = shifted(surface, plate)
        return surface, shifted_segmentation(seg, surface, plate), plate.rms_um
    if (cover := read_cover_motion(faced, report)) is not None:
        # No plate seen (under a liquid its delay puts it beyond the range): the motion read
        # off the cover's face instead (``cover_motion``).
        return (*shifted_by_cover(seg, surface, cover), None)
    return surface, seg, None


def _read_beside(surface: SurfaceMap, plane: Plane | None) -> Future[PlateMotion | None]:
    """The plate's motion (``plate_motion``) read on the pool while the segmentation's debris
    steps run: the reading needs only the surface and the platform (on the full grid ~1.3 ms
    of mostly numpy beside ~0.75 ms of ``nogil`` kernels: the stage's main thread spends
    ~2.5 ms less CPU, measured; the same results, ``test_segment_stage_fast``)."""
    if not PLATE_MOTION:
        return beside(lambda: None)
    return beside(lambda: read_plate_motion(surface, plane))


def _moved(seg: Segmentation, origin_mm: FloatArray) -> Segmentation:
    """A region's segmentation in the oct frame: its points and plane moved by the region's
    corner (its masks and grid indices stay the region's)."""
    detail = seg.detail_points_mm
    plane = seg.platform
    return dataclasses.replace(
        seg,
        points_mm=seg.points_mm + origin_mm,
        detail_points_mm=None if detail is None else detail + origin_mm,
        platform=None
        if plane is None
        else dataclasses.replace(plane, point_mm=plane.point_mm + origin_mm),
    )
