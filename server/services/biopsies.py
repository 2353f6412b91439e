"""Biopsies: acquiring one now (a reference, or a follow-up of one), and laying a follow-up on
its reference.

An acquisition takes a C-scan where the sample lies (the robot does not move) and estimates
its pose: a reference's by the paper's PCA (``server.servo.session.acquire_reference``: there
is nothing yet to register onto), a follow-up's against its reference, with the estimator a
servo job's follow-up uses. It is refused before the scan for a reference of another sample,
stale segmentation parameters, too little room or a busy rig, and after it when the sample is
not fully in view.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.core.jsonable import to_jsonable
from server.devices.interfaces import DeviceError
from server.estimation.estimator import Method
from server.estimation.platform_shift import OFFSET_METHOD, OFFSET_METHOD_KEY
from server.estimation.segmentation import SegmentationParams
from server.services.comparison import CloudComparison, compare_clouds
from server.services.context import Context
from server.services.errors import Conflict, DeviceFailure, Unprocessable
from server.services.job_records import device_settings
from server.services.lookups import load_biopsy, load_sample, sample_segmentation
from server.services.reference_check import ReferenceCheck, check_reference, fragments
from server.services.robot import limit_warning
from server.services.space import require_acquisition_space
from server.servo.cover_tilt import cover_tilt
from server.servo.observe import observe
from server.servo.session import (
    ReferenceAcquisition,
    acquire_reference,
    build_reference,
    reference_problem,
)
from server.store import repository as repo
from server.store.clouds import PointCloud
from server.store.models import Biopsy, BiopsyRole, Sample

#: Fewest segmented points a reference must have: four times the loop's floor, so that its
#: "fewer than 25 % of the reference's points" rule has room.


@dataclasses.dataclass(frozen=True)
class Acquired:
    """A biopsy just acquired and stored."""

    biopsy: Biopsy
    workspace_warning: str | None
    """For a reference taken with an axis near its travel limit: how little room a
    repositioning to it has, in words (``limit_warning``)."""


#: The key of a reference's check in its stored quality figures (computed once, at
#: acquisition: ``reference_check``).
REFERENCE_CHECK_KEY = "reference_check"


def stored_reference_check(biopsy: Biopsy) -> ReferenceCheck | None:
    """The check stored with a reference at acquisition (None: a follow-up, or older)."""
    stored = (biopsy.quality or {}).get(REFERENCE_CHECK_KEY)
    return None if not isinstance(stored, dict) else ReferenceCheck(**stored)


def acquire_biopsy(
    ctx: Context,
    session: Session,
    *,
    sample_id: int,
    role: BiopsyRole,
    reference_biopsy_id: int | None,
    method: Method,
    actor: str,
) -> Acquired:
    """Acquire a biopsy of sample ``sample_id`` now, in ``actor``'s name: a reference, or a
    follow-up of ``reference_biopsy_id`` with its pose estimated against it by ``method``.
    NotFound, Conflict, Unprocessable, DeviceFailure, InsufficientStorage, StorageRefused or
    RigBusyError, in words, when it cannot be done."""
    sample = load_sample(session, sample_id)
    reference = None
    if role is BiopsyRole.FOLLOW_UP:
        assert reference_biopsy_id is not None  # the request insists
        reference = load_biopsy(session, reference_biopsy_id)
        if reference.role is not BiopsyRole.REFERENCE or reference.sample_id != sample.id:
            raise Conflict(
                f"biopsy {reference.id} is not a reference of sample {sample.id}; give one "
                f"of its references (GET /api/v1/samples/{sample.id}/biopsies?role=reference)",
                kind="not-a-reference",
            )
    params = sample_segmentation(sample, reference=reference)
    what = "a follow-up acquisition" if reference is not None else "a reference acquisition"
    require_acquisition_space(ctx, what=what)
    acq = _scan(ctx, reference, params=params, method=method, what=what)
    why = reference_problem(acq.estimate)
    if why is not None:
        blanked = cover_tilt(acq.estimate) is not None
        raise Conflict(why, kind="cover-blanks-sample" if blanked else "sample-not-in-view")
    rig = ctx.rig
    quality = to_jsonable(acq.estimate.quality)
    quality[OFFSET_METHOD_KEY] = OFFSET_METHOD  # what the stored platform offset compares with
    if reference is None:
        check = _check_reference(ctx, session, sample, acq)
        quality[REFERENCE_CHECK_KEY] = dataclasses.asdict(check)
    biopsy = repo.create_biopsy(
        session,
        sample=sample,
        role=role,
        volume=acq.volume,
        cloud_points=acq.estimate.points_mm,
        T_oct_sample=acq.estimate.T_oct_sample,
        robot_q=acq.robot_q,
        quality=quality,
        device_settings=device_settings(
            rig, method=acq.estimate.method, segmentation_params=params.to_dict()
        ),
        acquired_by=actor,
        data_dir=ctx.data_dir,
        reference_biopsy=reference,
        rig_id=rig.rig_id,
    )
    ctx.metrics.acquisitions.inc()
    if ctx.scene is not None and reference is None:
        ctx.scene.show_reference(acq.estimate.points_mm, acq.estimate.T_oct_sample)
    # A reference near a limit leaves little room to reposition to it: say so, with the room.
    warning = limit_warning(acq.robot_q, rig.hexapod.limits) if reference is None else None
    return Acquired(biopsy=biopsy, workspace_warning=warning)


def _check_reference(
    ctx: Context, session: Session, sample: Sample, acq: ReferenceAcquisition
) -> ReferenceCheck:
    """A new reference's surface against the sample's latest reference not warned of (else
    its latest; any rig): its point
    count and its pieces seen from above (the previous one's as stored with it, else counted
    from its stored cloud on this scan's grid)."""
    volume = acq.volume

    def pieces(points_mm: np.ndarray) -> int:  # on this scan's grid
        shape_xy = (volume.shape[0], volume.shape[1])
        return fragments(
            points_mm,
            shape_xy=shape_xy,
            voxel_size_um=volume.voxel_size_um,
            origin_mm=volume.origin_mm,
        )

    rows = session.scalars(
        select(Biopsy)
        .where(Biopsy.sample_id == sample.id, Biopsy.role == BiopsyRole.REFERENCE)
        .order_by(Biopsy.acquired_at.desc(), Biopsy.id.desc())
    ).all()
    checks = [stored_reference_check(row) for row in rows]
    # The latest reference not itself warned of (a second dim one is no baseline), else the
    # latest.
    kept = [i for i, c in enumerate(checks) if c is None or c.ok] or [0]
    previous = rows[kept[0]] if rows else None
    before = checks[kept[0]] if rows else None
    previous_fragments = None if before is None else before.fragments
    if previous is not None and previous_fragments is None:
        cloud = repo.open_biopsy_cloud(previous, ctx.data_dir)
        previous_fragments = pieces(cloud.points_mm)
    return check_reference(
        surface_points=len(acq.estimate.points_mm),
        fragments_now=pieces(acq.estimate.points_mm),
        previous_id=None if previous is None else previous.id,
        previous_points=None if previous is None else previous.n_points,
        previous_fragments=previous_fragments,
    )


def _scan(
    ctx: Context,
    reference: Biopsy | None,
    *,
    params: SegmentationParams,
    method: Method,
    what: str,
) -> ReferenceAcquisition:
    """The C-scan and its estimate, with the rig claimed for ``what`` meanwhile."""
    rig = ctx.rig
    rig.try_claim(what)
    try:
        if reference is None:
            return acquire_reference(
                scanner=rig.scanner,
                hexapod=rig.hexapod,
                T_oct_base_estimate=rig.T_oct_base_estimate,
                params=params,
            )
        return _acquire_followup(ctx, reference, params=params, method=method)
    except DeviceError as exc:
        raise DeviceFailure(
            f"the scanner failed: {exc}; check it (GET /api/v1/devices), then retry",
            kind="device",
        ) from None
    except ValueError as exc:
        raise Unprocessable(
            f"the sample's segmentation parameters do not work here: {exc}", kind="segment"
        ) from None
    finally:
        rig.release()


def _acquire_followup(
    ctx: Context, reference: Biopsy, *, params: SegmentationParams, method: Method
) -> ReferenceAcquisition:
    """A C-scan now, its pose estimated against ``reference`` as a servo job's follow-up is
    (the same estimator; no previous pose: the reference's axes sign the PCA frame)."""
    rig = ctx.rig
    cloud = repo.open_biopsy_cloud(reference, ctx.data_dir)
    target = build_reference(
        cloud.points_mm, method=method, params=params, T_oct_sample=reference.T_oct_sample
    )
    # As ``acquire_reference`` does, with this estimator instead of the bare PCA.
    q = np.asarray(rig.hexapod.q(), dtype=np.float64)
    seen = observe(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.T_oct_base_estimate,
        estimator=target.estimator,
    )
    return ReferenceAcquisition(volume=seen.volume, estimate=seen.estimate, robot_q=q)


# -- a follow-up on its reference -----------------------------------------------------------
def followup_rows(session: Session, biopsy_id: int) -> tuple[Biopsy, Biopsy]:
    """(follow-up, its reference); Conflict for a reference biopsy."""
    biopsy = load_biopsy(session, biopsy_id)
    if biopsy.role is not BiopsyRole.FOLLOW_UP or biopsy.reference_biopsy_id is None:
        raise Conflict(
            f"biopsy {biopsy.id} is a reference; compare one of its follow-ups instead",
            kind="not-a-follow-up",
        )
    return biopsy, load_biopsy(session, biopsy.reference_biopsy_id)


def compare_rows(
    data_dir: Path, biopsy: Biopsy, reference: Biopsy
) -> tuple[Biopsy, Biopsy, PointCloud, CloudComparison]:
    """(follow-up, its reference, the follow-up's cloud, their comparison) once the rows are
    read (no session needed); Conflict for an empty cloud."""
    fu_cloud = repo.open_biopsy_cloud(biopsy, data_dir)
    ref_cloud = repo.open_biopsy_cloud(reference, data_dir)
    try:
        result = compare_clouds(
            followup_points_mm=fu_cloud.points_mm,
            reference_points_mm=ref_cloud.points_mm,
            T_oct_followup=biopsy.T_oct_sample,
            T_oct_reference=reference.T_oct_sample,
        )
    except ValueError as exc:
        raise Conflict(f"cannot compare: {exc}", kind="empty-cloud") from None
    return biopsy, reference, fu_cloud, result


def compare_followup(
    session: Session, data_dir: Path, biopsy_id: int
) -> tuple[Biopsy, Biopsy, PointCloud, CloudComparison]:
    """``compare_rows`` of a follow-up read by id: the comparison route's and the 3D
    view's."""
    return compare_rows(data_dir, *followup_rows(session, biopsy_id))
