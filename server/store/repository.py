"""What the API calls: small functions over a SQLAlchemy ``Session``.

Each write function (here and in ``patients``, ``jobs``, ``tokens``, ``audit``) is one unit of
work: it validates, writes, records an audit event (who, what, when) and commits, so a caller
never commits half a thing; on an error it rolls back and raises. A biopsy's bulk files are
written atomically *before* its row is inserted and removed again if the insert fails, so the
database never points at a file that is not there (``biopsy_files``). Biopsies have no update
path; ``delete_biopsy`` needs ``admin=True``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.core.jsonable import float_list, to_jsonable
from server.devices.interfaces import Volume
from server.store.audit import add_audit, audit, commit, list_audit, page
from server.store.biopsy_files import (
    NewBiopsyFolder,
    Trash,
    biopsy_file,
    biopsy_folders,
    open_biopsy_cloud,
    open_biopsy_volume,
    sweep_orphan_files,
    unarchive,
)
from server.store.errors import ConflictError
from server.store.jobs import (
    append_trace,
    create_job,
    get_job,
    get_trace,
    list_jobs,
    update_job_state,
)
from server.store.models import (
    DEFAULT_RIG_ID,
    Biopsy,
    BiopsyRole,
    Sample,
    ServoJob,
    Site,
    utcnow,
)
from server.store.patients import (
    create_patient,
    create_sample,
    get_patient,
    get_sample,
    list_patients,
    set_sample_notes,
)
from server.store.sites import create_site, delete_site, get_site, list_sites
from server.store.space import SpaceReserve
from server.store.tokens import (
    create_token,
    hash_token,
    list_tokens,
    lookup_token,
    new_token_secret,
    revoke_token,
)

# The API imports everything from here; patients, biopsy files, jobs, tokens and audit live
# in their own modules.
__all__ = [
    "append_trace",
    "audit",
    "biopsy_file",
    "create_biopsy",
    "create_job",
    "create_patient",
    "create_sample",
    "create_site",
    "create_token",
    "delete_biopsy",
    "delete_site",
    "get_biopsy",
    "get_job",
    "get_patient",
    "get_sample",
    "get_site",
    "get_trace",
    "hash_token",
    "list_audit",
    "list_biopsies",
    "list_jobs",
    "list_patients",
    "list_sites",
    "list_tokens",
    "lookup_token",
    "new_token_secret",
    "open_biopsy_cloud",
    "open_biopsy_volume",
    "revoke_token",
    "set_sample_notes",
    "sweep_orphan_files",
    "update_job_state",
]


def create_biopsy(
    session: Session,
    *,
    sample: Sample,
    role: BiopsyRole | str,
    volume: Volume,
    cloud_points: npt.ArrayLike,
    T_oct_sample: npt.ArrayLike,
    robot_q: npt.ArrayLike,
    quality: Mapping[str, Any] | Any,
    device_settings: Mapping[str, Any],
    acquired_by: str,
    data_dir: Path,
    reference_biopsy: Biopsy | None = None,
    cloud_intensity: npt.ArrayLike | None = None,
    rig_id: str = DEFAULT_RIG_ID,
) -> Biopsy:
    """Store a new biopsy acquired on the rig ``rig_id``: its C-scan (OME-Zarr) and cloud
    (PLY) under ``<data_dir>/biopsies/<uuid>/``, then its row. A follow-up names its reference
    biopsy (same sample, any rig). ``quality`` is a mapping or a dataclass (e.g. the
    estimator's)."""
    role = BiopsyRole(role)
    _check_lineage(role, sample=sample, reference_biopsy=reference_biopsy)
    points = np.asarray(cloud_points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"cloud_points must be (n, 3), not {points.shape}")
    T = float_list(T_oct_sample, shape=(4, 4), name="T_oct_sample")
    q = float_list(robot_q, shape=(6,), name="robot_q")
    folder = NewBiopsyFolder.create(data_dir)
    try:
        files = folder.write(volume, points, intensity=cloud_intensity)
        biopsy = Biopsy(
            sample_id=sample.id,
            role=role,
            reference_biopsy_id=reference_biopsy.id if reference_biopsy else None,
            acquired_at=volume.acquired_at,
            acquired_by=acquired_by,
            device_settings=_device_settings(volume, device_settings),
            volume_path=files.volume_path,
            volume_sha256=files.volume_sha256,
            cloud_path=files.cloud_path,
            cloud_sha256=files.cloud_sha256,
            T_oct_sample=T,
            robot_q=q,
            quality={"n_points": int(points.shape[0])} | to_jsonable(quality),
            n_points=int(points.shape[0]),
            created_at=utcnow(),
            rig_id=rig_id,
        )
        session.add(biopsy)
        session.flush()
        add_audit(
            session,
            actor=acquired_by,
            action="biopsy.create",
            target=f"biopsy/{biopsy.id}",
            detail={"sample_id": sample.id, "role": role.value},
            rig_id=rig_id,
        )
        commit(session)
    except BaseException:
        session.rollback()
        folder.remove()
        raise
    return biopsy


def _check_lineage(role: BiopsyRole, *, sample: Sample, reference_biopsy: Biopsy | None) -> None:
    """A follow-up names a reference biopsy of the same sample; a reference names none."""
    if role is BiopsyRole.FOLLOW_UP:
        if reference_biopsy is None:
            raise ValueError("a follow-up biopsy needs its reference_biopsy")
        if reference_biopsy.role is not BiopsyRole.REFERENCE:
            raise ValueError(f"biopsy {reference_biopsy.id} is not a reference biopsy")
        if reference_biopsy.sample_id != sample.id:
            raise ValueError("a follow-up must be of the same sample as its reference")
    elif reference_biopsy is not None:
        raise ValueError("a reference biopsy has no reference_biopsy")


def _device_settings(volume: Volume, device_settings: Mapping[str, Any]) -> dict[str, Any]:
    """The scan's settings as stored: its grid first, then what the devices say."""
    return {
        "shape_xyz": list(volume.shape),
        "voxel_size_um": list(volume.voxel_size_um),
        "fov_mm": list(volume.fov_mm),
    } | to_jsonable(device_settings)


def get_biopsy(session: Session, biopsy_id: int) -> Biopsy | None:
    return session.get(Biopsy, biopsy_id)


def list_biopsies(
    session: Session,
    *,
    sample: Sample | None = None,
    role: BiopsyRole | str | None = None,
    offset: int = 0,
    limit: int = 100,
) -> list[Biopsy]:
    offset, limit = page(offset, limit)
    q = sa.select(Biopsy).order_by(Biopsy.id).offset(offset).limit(limit)
    if sample is not None:
        q = q.where(Biopsy.sample_id == sample.id)
    if role is not None:
        q = q.where(Biopsy.role == BiopsyRole(role))
    return list(session.scalars(q))


def delete_biopsy(
    session: Session,
    *,
    biopsy: Biopsy,
    data_dir: Path,
    admin: bool,
    actor: str,
    reserve: SpaceReserve | None = None,
) -> None:
    """Delete a biopsy, its files and the finished servo jobs that repositioned to it.

    Needs ``admin=True`` (PermissionError otherwise). ConflictError while a follow-up biopsy
    refers to it or a job using it is still queued or running. The biopsy's folder is first
    renamed to a trash name (``Trash``), then the rows go (on a full disk through
    ``reserve``), then the files; when the commit fails the folder is renamed back."""
    if not admin:
        raise PermissionError("deleting a biopsy needs an explicit admin call")
    biopsy_id, sample_id = biopsy.id, biopsy.sample_id
    data_dir = Path(data_dir)
    folders = biopsy_folders(biopsy, data_dir)

    def delete_rows() -> None:
        _delete_rows(session, biopsy_id=biopsy_id, sample_id=sample_id, actor=actor)

    trash = Trash(biopsy_id)
    try:
        trash.move(folders)
        if reserve is not None:
            reserve.critical(delete_rows)
        else:
            delete_rows()
    except BaseException:
        session.rollback()
        trash.put_back()
        raise
    trash.empty()
    unarchive(data_dir, folders, biopsy_id=biopsy_id)
    if reserve is not None:
        reserve.ensure()  # the delete freed space: hold the reserve again


def _delete_rows(session: Session, *, biopsy_id: int, sample_id: int, actor: str) -> None:
    """The biopsy's row and its ended jobs', audited, in one commit (ConflictError while a
    follow-up refers to it or one of its jobs has not ended)."""
    followups = session.scalars(
        sa.select(Biopsy.id).where(Biopsy.reference_biopsy_id == biopsy_id)
    ).all()
    if followups:
        raise ConflictError(f"biopsy {biopsy_id} is the reference of follow-ups {list(followups)}")
    jobs = session.scalars(
        sa.select(ServoJob).where(ServoJob.reference_biopsy_id == biopsy_id)
    ).all()
    live = [j.id for j in jobs if not j.state.terminal]
    if live:
        raise ConflictError(f"servo jobs {live} on biopsy {biopsy_id} have not ended")
    for job in jobs:
        session.delete(job)
    # Its sites go with it (the foreign key cascades too; said here for every backend).
    sites = len(session.scalars(sa.select(Site.id).where(Site.biopsy_id == biopsy_id)).all())
    session.execute(sa.delete(Site).where(Site.biopsy_id == biopsy_id))
    session.execute(
        sa.update(ServoJob)
        .where(ServoJob.followup_biopsy_id == biopsy_id)
        .values(followup_biopsy_id=None)
    )
    add_audit(
        session,
        actor=actor,
        action="biopsy.delete",
        target=f"biopsy/{biopsy_id}",
        detail={
            "deleted_jobs": [j.id for j in jobs],
            "deleted_sites": sites,
            "sample_id": sample_id,
        },
    )
    row = session.get(Biopsy, biopsy_id)
    if row is not None:
        session.delete(row)
    commit(session)
