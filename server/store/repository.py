"""What the API calls: small functions over a SQLAlchemy ``Session``.

Each write function (here and in ``jobs``, ``tokens``, ``audit``) is one unit of work: it
validates, writes, records an audit event (who, what, when) and commits, so a caller never
commits half a thing; on an error it rolls back and raises. A biopsy's bulk files are written
atomically *before* its row is inserted and removed again if the insert fails, so the database
never points at a file that is not there. Biopsies have no update path; ``delete_biopsy``
needs ``admin=True``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.files import remove_path, verify
from server.core.jsonable import float_list, to_jsonable
from server.devices.files.omezarr import read_volume, write_volume
from server.devices.interfaces import Volume
from server.store.archive import archive_for
from server.store.audit import add_audit, audit, commit, insert_audited, list_audit, page
from server.store.clouds import PointCloud, read_ply, write_ply
from server.store.errors import ConflictError, FilesNotHereError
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
    Patient,
    Sample,
    ServoJob,
    utcnow,
)
from server.store.space import TRASH_PREFIX, SpaceReserve, Sweep, sweep_orphans
from server.store.tokens import (
    create_token,
    hash_token,
    list_tokens,
    lookup_token,
    new_token_secret,
    revoke_token,
)

# The API imports everything from here; jobs, tokens and audit live in their own modules.
__all__ = [
    "append_trace",
    "audit",
    "biopsy_file",
    "create_biopsy",
    "create_job",
    "create_patient",
    "create_sample",
    "create_token",
    "delete_biopsy",
    "get_biopsy",
    "get_job",
    "get_patient",
    "get_sample",
    "get_trace",
    "hash_token",
    "list_audit",
    "list_biopsies",
    "list_jobs",
    "list_patients",
    "list_tokens",
    "lookup_token",
    "new_token_secret",
    "open_biopsy_cloud",
    "open_biopsy_volume",
    "revoke_token",
    "sweep_orphan_files",
    "update_job_state",
]

log = logging.getLogger("octservo.store")

BIOPSIES_DIR = "biopsies"
VOLUME_NAME = "volume.ome.zarr"
CLOUD_NAME = "cloud.ply"


# -- patients and samples ------------------------------------------------------------------


def create_patient(session: Session, *, external_id: str, actor: str) -> Patient:
    """Register a patient by the LIMS's pseudonymous id. ConflictError if it exists."""
    external_id = external_id.strip()
    if not external_id:
        raise ValueError("external_id is empty")
    patient = Patient(external_id=external_id, created_at=utcnow())
    session.add(patient)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise ConflictError(f"a patient with external id {external_id!r} exists") from None
    add_audit(session, actor=actor, action="patient.create", target=f"patient/{patient.id}")
    commit(session)
    return patient


def get_patient(session: Session, patient_id: int) -> Patient | None:
    return session.get(Patient, patient_id)


def list_patients(
    session: Session, *, external_id: str | None = None, offset: int = 0, limit: int = 100
) -> list[Patient]:
    """Patients in registration order, optionally only the one with ``external_id``."""
    offset, limit = page(offset, limit)
    q = sa.select(Patient).order_by(Patient.id).offset(offset).limit(limit)
    if external_id is not None:
        q = q.where(Patient.external_id == external_id)
    return list(session.scalars(q))


def create_sample(
    session: Session,
    *,
    patient: Patient,
    label: str,
    kind: str,
    segmentation_params: Mapping[str, Any] | None = None,
    notes: str = "",
    actor: str,
) -> Sample:
    sample = Sample(
        patient_id=patient.id,
        label=label,
        kind=kind,
        notes=notes,
        segmentation_params=to_jsonable(segmentation_params or {}),
        created_at=utcnow(),
    )
    insert_audited(
        session,
        sample,
        actor=actor,
        action="sample.create",
        kind="sample",
        detail={"patient_id": patient.id},
    )
    return sample


def set_sample_notes(session: Session, sample: Sample, *, notes: str, actor: str) -> Sample:
    """Replace a sample's notes (audited with their length, not their text). Commits."""
    before = len(sample.notes)
    sample.notes = notes
    add_audit(
        session,
        actor=actor,
        action="sample.notes",
        target=f"sample/{sample.id}",
        detail={"chars_before": before, "chars": len(notes)},
    )
    commit(session)
    return sample


def get_sample(session: Session, sample_id: int) -> Sample | None:
    return session.get(Sample, sample_id)


# -- biopsies ------------------------------------------------------------------------------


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
    if role is BiopsyRole.FOLLOW_UP:
        if reference_biopsy is None:
            raise ValueError("a follow-up biopsy needs its reference_biopsy")
        if reference_biopsy.role is not BiopsyRole.REFERENCE:
            raise ValueError(f"biopsy {reference_biopsy.id} is not a reference biopsy")
        if reference_biopsy.sample_id != sample.id:
            raise ValueError("a follow-up must be of the same sample as its reference")
    elif reference_biopsy is not None:
        raise ValueError("a reference biopsy has no reference_biopsy")
    points = np.asarray(cloud_points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"cloud_points must be (n, 3), not {points.shape}")
    T = float_list(T_oct_sample, shape=(4, 4), name="T_oct_sample")
    q = float_list(robot_q, shape=(6,), name="robot_q")
    quality_json = {"n_points": int(points.shape[0])} | to_jsonable(quality)
    settings = {
        "shape_xyz": list(volume.shape),
        "voxel_size_um": list(volume.voxel_size_um),
        "fov_mm": list(volume.fov_mm),
    } | to_jsonable(device_settings)

    data_dir = Path(data_dir)
    rel_dir = Path(BIOPSIES_DIR, uuid.uuid4().hex)
    abs_dir = data_dir / rel_dir
    archive = archive_for(data_dir)
    try:
        volume_sha = write_volume(abs_dir / VOLUME_NAME, volume)
        cloud_sha = write_ply(abs_dir / CLOUD_NAME, points, intensity=cloud_intensity)
        if archive is not None:  # published before the row: a row never points at nothing
            archive.publish(abs_dir, rel_dir.as_posix())
        biopsy = Biopsy(
            sample_id=sample.id,
            role=role,
            reference_biopsy_id=reference_biopsy.id if reference_biopsy else None,
            acquired_at=volume.acquired_at,
            acquired_by=acquired_by,
            device_settings=settings,
            volume_path=(rel_dir / VOLUME_NAME).as_posix(),
            volume_sha256=volume_sha,
            cloud_path=(rel_dir / CLOUD_NAME).as_posix(),
            cloud_sha256=cloud_sha,
            T_oct_sample=T,
            robot_q=q,
            quality=quality_json,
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
        remove_path(abs_dir)
        if archive is not None:
            try:
                archive.delete(rel_dir.as_posix())
            except Exception:  # the next start's sweep removes it
                log.warning("could not remove %s from the archive", rel_dir, exc_info=True)
        raise
    return biopsy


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


def biopsy_file(
    biopsy: Biopsy, data_dir: Path, which: Literal["volume", "cloud"], *, check: bool = True
) -> Path:
    """Absolute path of a biopsy's OME-Zarr directory or PLY file, its SHA-256 checked first
    (StoreIntegrityError when missing or changed). With an archive (``archive.attach``), a
    biopsy folder this data dir lacks (taken on another rig) is fetched from it first."""
    rel, sha = (
        (biopsy.volume_path, biopsy.volume_sha256)
        if which == "volume"
        else (biopsy.cloud_path, biopsy.cloud_sha256)
    )
    path = Path(data_dir) / rel
    archive = archive_for(Path(data_dir))
    if archive is not None and not path.exists():
        folder = Path(rel).parent
        with contextlib.suppress(FileExistsError):  # another request fetched it meanwhile
            archive.fetch(folder.as_posix(), Path(data_dir) / folder)
    if check and not path.exists():
        raise FilesNotHereError(
            f"biopsy {biopsy.id}'s {which} is missing from this server's data dir",
            biopsy_id=biopsy.id,
            rig_id=biopsy.rig_id,
        )
    if check:
        verify(path, sha)
    return path


def open_biopsy_volume(biopsy: Biopsy, data_dir: Path) -> Volume:
    """The biopsy's C-scan, after checking its SHA-256."""
    return read_volume(biopsy_file(biopsy, data_dir, "volume"))


def open_biopsy_cloud(biopsy: Biopsy, data_dir: Path) -> PointCloud:
    """The biopsy's segmented cloud (mm, oct frame), after checking its SHA-256."""
    return read_ply(biopsy_file(biopsy, data_dir, "cloud"))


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
    renamed to a trash name (a rename needs no space, and fails on a read-only store before
    anything changed), then the rows go (on a full disk through ``reserve``), then the files;
    when the commit fails the folder is renamed back. A trash folder a crash left is put back
    or removed at the next start (``space.sweep_orphans``)."""
    if not admin:
        raise PermissionError("deleting a biopsy needs an explicit admin call")
    biopsy_id, sample_id = biopsy.id, biopsy.sample_id
    data_dir = Path(data_dir)
    folders = list(
        dict.fromkeys((data_dir / rel).parent for rel in (biopsy.volume_path, biopsy.cloud_path))
    )

    def delete_rows() -> None:
        followups = session.scalars(
            sa.select(Biopsy.id).where(Biopsy.reference_biopsy_id == biopsy_id)
        ).all()
        if followups:
            raise ConflictError(
                f"biopsy {biopsy_id} is the reference of follow-ups {list(followups)}"
            )
        jobs = session.scalars(
            sa.select(ServoJob).where(ServoJob.reference_biopsy_id == biopsy_id)
        ).all()
        live = [j.id for j in jobs if not j.state.terminal]
        if live:
            raise ConflictError(f"servo jobs {live} on biopsy {biopsy_id} have not ended")
        for job in jobs:
            session.delete(job)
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
            detail={"deleted_jobs": [j.id for j in jobs], "sample_id": sample_id},
        )
        row = session.get(Biopsy, biopsy_id)
        if row is not None:
            session.delete(row)
        commit(session)

    moved: list[tuple[Path, Path]] = []
    try:
        for folder in folders:
            if folder.exists() and folder.parent.name == BIOPSIES_DIR:
                trash = folder.with_name(f"{TRASH_PREFIX}{folder.name}")
                os.rename(folder, trash)
                moved.append((folder, trash))
        if reserve is not None:
            reserve.critical(delete_rows)
        else:
            delete_rows()
    except BaseException:
        session.rollback()
        for folder, trash in reversed(moved):
            os.rename(trash, folder)
        raise
    for _folder, trash in moved:
        try:
            remove_path(trash)
        except OSError:  # the row is gone; the next start sweeps the rest
            log.warning("biopsy %s: could not remove %s", biopsy_id, trash, exc_info=True)
    archive = archive_for(data_dir)
    if archive is not None:
        for folder in folders:
            try:
                archive.delete(folder.relative_to(data_dir).as_posix())
            except Exception:  # unreferenced now: the next start's sweep removes it
                log.warning("biopsy %s: could not remove it from the archive", biopsy_id)
    if reserve is not None:
        reserve.ensure()  # the delete freed space: hold the reserve again


def sweep_orphan_files(session: Session, *, data_dir: Path, actor: str) -> Sweep:
    """At startup: remove the biopsy folders no row references and the leftovers of atomic
    writes (``space.sweep_orphans``); one audit event with their count and bytes."""
    referenced = {
        Path(rel).parts[1]
        for rel in session.scalars(
            sa.select(Biopsy.volume_path).union(sa.select(Biopsy.cloud_path))
        )
        if len(Path(rel).parts) > 1 and Path(rel).parts[0] == BIOPSIES_DIR
    }
    sweep = sweep_orphans(Path(data_dir), biopsies_dir=BIOPSIES_DIR, referenced=referenced)
    archive = archive_for(Path(data_dir))
    if archive is not None:
        try:
            gone = archive.sweep_unpublished(BIOPSIES_DIR, referenced=referenced)
        except Exception:
            log.warning("could not sweep the archive %s", archive.url, exc_info=True)
            gone = []
        if gone:
            log.warning("removed %d unpublished upload(s) from the archive", len(gone))
    if sweep.count:
        audit(
            session,
            actor=actor,
            action="store.sweep",
            target="store",
            detail={
                "removed": sweep.count,
                "bytes": sweep.n_bytes,
                "paths": list(sweep.paths[:50]),
            },
        )
    return sweep
