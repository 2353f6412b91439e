"""SQLAlchemy 2 models of the sessions store (SPEC §5).

Every timestamp is timezone-aware UTC (``UtcDateTime``). 4x4 transforms, 6-vectors and
settings are JSON columns of plain lists and dicts. Enumerations are stored as short strings
with a CHECK constraint (``native_enum=False``) so SQLite and PostgreSQL share one schema.

Changing a model means a new Alembic revision in ``migrations/versions/`` (the test suite
checks that the migrations and these models agree).
"""

from __future__ import annotations

import datetime as dt
import enum
from typing import Any, ClassVar

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

from server.core.vocabulary import JobState  # defined once, for the loop and the store
from server.store.errors import ImmutableBiopsyError


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UtcDateTime(sa.TypeDecorator[dt.datetime]):
    """A timezone-aware UTC datetime on every backend.

    SQLite keeps no zone, so values are normalised to UTC on the way in and tagged UTC on the
    way out; naive datetimes are refused rather than guessed."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: sa.Dialect) -> Any:
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value!r}: store timezone-aware UTC times")
        value = value.astimezone(dt.UTC)
        # SQLite's DATETIME is a string without zone: store the UTC wall time.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: dt.datetime | None, dialect: sa.Dialect) -> Any:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


#: Rig ids are short (``[a-z0-9-]{1,40}``, ``server.rigs.config``); rows written before rigs
#: had ids belong to the simulated rig, ``sim``.
RIG_ID_LENGTH = 40
DEFAULT_RIG_ID = "sim"


def _rig_id_column() -> Mapped[str]:
    return mapped_column(
        sa.String(RIG_ID_LENGTH), default=DEFAULT_RIG_ID, server_default=DEFAULT_RIG_ID, index=True
    )


class BiopsyRole(enum.StrEnum):
    REFERENCE = "reference"
    FOLLOW_UP = "follow-up"


class TokenRole(enum.StrEnum):
    ADMIN = "admin"
    OPERATOR = "operator"
    LIMS = "lims"
    VIEWER = "viewer"


def _enum(cls: type[enum.Enum], name: str) -> sa.Enum:
    return sa.Enum(
        cls,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=16,
        values_callable=lambda e: [m.value for m in e],
        validate_strings=True,
    )


class Base(DeclarativeBase):
    # none_as_null: a Python None is SQL NULL, not the JSON text 'null'.
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UtcDateTime,
        dict[str, Any]: sa.JSON(none_as_null=True),
        list[Any]: sa.JSON(none_as_null=True),
    }
    # Named constraints, so later Alembic batch migrations can address them on SQLite.
    metadata = sa.MetaData(
        naming_convention={
            "ix": "ix_%(table_name)s_%(column_0_N_name)s",
            "uq": "uq_%(table_name)s_%(column_0_N_name)s",
            "ck": "ck_%(table_name)s_%(constraint_name)s",
            "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
            "pk": "pk_%(table_name)s",
        }
    )


class Patient(Base):
    __tablename__ = "patient"

    id: Mapped[int] = mapped_column(primary_key=True)
    external_id: Mapped[str] = mapped_column(sa.String(128), unique=True)
    """The LIMS's pseudonymous id; no names or other identifying data are stored."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    samples: Mapped[list[Sample]] = relationship(back_populates="patient", order_by="Sample.id")


#: Longest sample notes (characters).
NOTES_MAX_CHARS = 2000


class Sample(Base):
    __tablename__ = "sample"

    id: Mapped[int] = mapped_column(primary_key=True)
    patient_id: Mapped[int] = mapped_column(sa.ForeignKey("patient.id"), index=True)
    label: Mapped[str] = mapped_column(sa.String(200))
    kind: Mapped[str] = mapped_column(sa.String(100))
    """Tissue type."""
    notes: Mapped[str] = mapped_column(sa.String(NOTES_MAX_CHARS), default="", server_default="")
    """The pathologist's or the lab's free text about the sample (what it is, how it was
    prepared, what to look at)."""
    segmentation_params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    patient: Mapped[Patient] = relationship(back_populates="samples")
    biopsies: Mapped[list[Biopsy]] = relationship(back_populates="sample", order_by="Biopsy.id")


class Biopsy(Base):
    """One stored 3D optical biopsy. Immutable: an UPDATE of its row raises."""

    __tablename__ = "biopsy"

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(sa.ForeignKey("sample.id"), index=True)
    role: Mapped[BiopsyRole] = mapped_column(_enum(BiopsyRole, "biopsy_role"))
    reference_biopsy_id: Mapped[int | None] = mapped_column(sa.ForeignKey("biopsy.id"), index=True)
    """For a follow-up: the reference biopsy it repositioned to."""
    acquired_at: Mapped[dt.datetime]
    acquired_by: Mapped[str] = mapped_column(sa.String(100))
    """Token (user) name that acquired it."""
    device_settings: Mapped[dict[str, Any]]
    """FOV, voxel size, preset, driver names, …"""
    volume_path: Mapped[str] = mapped_column(sa.String(500))
    """OME-Zarr directory, relative to the data dir (POSIX separators)."""
    volume_sha256: Mapped[str] = mapped_column(sa.String(64))
    cloud_path: Mapped[str] = mapped_column(sa.String(500))
    """Binary PLY of the segmented cloud (mm, oct frame), relative to the data dir."""
    cloud_sha256: Mapped[str] = mapped_column(sa.String(64))
    T_oct_sample: Mapped[list[Any]] = mapped_column("t_oct_sample")
    """Sample pose in the oct frame, 4x4 row-major, mm."""
    robot_q: Mapped[list[Any]]
    """Hexapod axes (X, Y, Z mm, U, V, W deg) at acquisition."""
    quality: Mapped[dict[str, Any]]
    """n_points, eigen ratios, touches_fov_border, …"""
    n_points: Mapped[int]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    rig_id: Mapped[str] = _rig_id_column()
    """The rig it was acquired on."""

    sample: Mapped[Sample] = relationship(back_populates="biopsies")
    reference_biopsy: Mapped[Biopsy | None] = relationship(remote_side=[id])


#: Longest site label (characters).
SITE_LABEL_MAX_CHARS = 200


class Site(Base):
    """A site a pathologist marked on a reference biopsy: a disc on its en-face view, where
    a repositioning naming it must bring the tissue back best (issue 23). Kept with the
    biopsy (deleted with it); a site itself is added or removed, never changed."""

    __tablename__ = "site"

    id: Mapped[int] = mapped_column(primary_key=True)
    biopsy_id: Mapped[int] = mapped_column(
        sa.ForeignKey("biopsy.id", ondelete="CASCADE"), index=True
    )
    label: Mapped[str] = mapped_column(sa.String(SITE_LABEL_MAX_CHARS))
    center_x_mm: Mapped[float]
    """Centre, x (fast axis) in the scanner (``oct``) frame at the reference, mm."""
    center_y_mm: Mapped[float]
    """Centre, y (slow axis) in the same frame, mm."""
    radius_mm: Mapped[float]
    """The disc's radius, mm (lateral: the site is every depth beneath the disc)."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    created_by: Mapped[str] = mapped_column(sa.String(100))
    """Token (user) name that marked it."""


class ServoJob(Base):
    __tablename__ = "servo_job"

    id: Mapped[int] = mapped_column(primary_key=True)
    reference_biopsy_id: Mapped[int] = mapped_column(sa.ForeignKey("biopsy.id"), index=True)
    # Always set (create_job; migration 0007 for older jobs). Nullable and without a foreign
    # key in the schema only because SQLite adds neither to a table without rebuilding it,
    # and that rebuild cascades to the trace rows.
    sample_id: Mapped[int] = mapped_column(nullable=True, index=True)
    """The reference biopsy's sample (copied at creation: a biopsy never changes sample)."""
    patient_id: Mapped[int] = mapped_column(nullable=True, index=True)
    """That sample's patient (copied likewise: a job reads whole from its own row)."""
    params: Mapped[dict[str, Any]]
    """method, gains, dt, tolerances, max_iterations, …"""
    state: Mapped[JobState] = mapped_column(
        _enum(JobState, "job_state"), default=JobState.QUEUED, index=True
    )
    reason: Mapped[str | None] = mapped_column(sa.Text)
    remedy: Mapped[dict[str, Any] | None]
    """A failed job's remedy a person can follow (``reach.Replacement.to_json``), or None."""
    bound: Mapped[dict[str, Any] | None]
    """An ended job's final error estimate and 95 % bound (``servo.bound.EndBound.to_json``:
    µm and deg), or None (too few scans, or ended before migration 0008)."""
    iteration: Mapped[int] = mapped_column(default=0)
    """Iterations done so far."""
    error: Mapped[list[Any] | None]
    """Latest feature error e (mm x3, deg x3), the final one once ended."""
    rig_time_s: Mapped[float | None]
    """Rig seconds since the loop started, at the latest iteration (its trace row's
    ``extra.rig_time_s``); None before the first."""
    site_tre_estimate_um: Mapped[float | None]
    """For a job naming a marked site: its latest estimate's predicted TRE there, µm (the
    trace row's ``extra.site_tre_estimate_um``); None without a site."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None]
    ended_at: Mapped[dt.datetime | None]
    followup_biopsy_id: Mapped[int | None] = mapped_column(sa.ForeignKey("biopsy.id"))
    created_by: Mapped[str] = mapped_column(sa.String(100))
    rig_id: Mapped[str] = _rig_id_column()
    """The rig that runs it: a server marks only its own rig's jobs interrupted at start-up."""

    reference_biopsy: Mapped[Biopsy] = relationship(foreign_keys=[reference_biopsy_id])
    followup_biopsy: Mapped[Biopsy | None] = relationship(foreign_keys=[followup_biopsy_id])
    trace: Mapped[list[TraceRow]] = relationship(
        back_populates="job",
        order_by="TraceRow.iteration",
        cascade="all, delete-orphan",
        passive_deletes=True,
    )


class TraceRow(Base):
    """One iteration of a servo job."""

    __tablename__ = "trace_row"

    job_id: Mapped[int] = mapped_column(
        sa.ForeignKey("servo_job.id", ondelete="CASCADE"), primary_key=True
    )
    iteration: Mapped[int] = mapped_column(primary_key=True)
    time_s: Mapped[float]
    """Seconds since the loop started."""
    T_oct_sample: Mapped[list[Any]] = mapped_column("t_oct_sample")
    error: Mapped[list[Any]]
    v_c: Mapped[list[Any]]
    robot_q: Mapped[list[Any]]
    n_points: Mapped[int]
    timings: Mapped[dict[str, Any]]
    """Stage timings in seconds."""
    extra: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """Any further per-iteration fields the loop records (commanded move, step scale, …)."""

    job: Mapped[ServoJob] = relationship(back_populates="trace")


class AuditEvent(Base):
    __tablename__ = "audit_event"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(sa.String(100))
    """Token name or role; never the token itself."""
    action: Mapped[str] = mapped_column(sa.String(64))
    """e.g. ``patient.create``."""
    target: Mapped[str] = mapped_column(sa.String(200), index=True)
    """e.g. ``patient/3``."""
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
    rig_id: Mapped[str | None] = mapped_column(sa.String(RIG_ID_LENGTH), index=True)
    """The rig an event happened on (jobs, biopsies, robot moves); None for the rest
    (patients, samples, tokens: the lab's, not a rig's)."""


class ApiToken(Base):
    __tablename__ = "api_token"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(100))
    role: Mapped[TokenRole] = mapped_column(_enum(TokenRole, "token_role"))
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    """SHA-256 hex of the secret; the secret itself is never stored."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None]

    @property
    def active(self) -> bool:
        return self.revoked_at is None


@event.listens_for(Biopsy, "before_update")
def _refuse_biopsy_update(mapper: Any, connection: Any, target: Biopsy) -> None:
    raise ImmutableBiopsyError(f"biopsy {target.id} is immutable; acquire a new one instead")


@event.listens_for(Session, "do_orm_execute")
def _refuse_bulk_biopsy_update(state: Any) -> None:
    # ORM-enabled update(Biopsy) statements bypass the mapper event above.
    if state.is_update and state.bind_mapper is not None and state.bind_mapper.class_ is Biopsy:
        raise ImmutableBiopsyError("biopsies are immutable; acquire a new one instead")


class RigLeaseRow(Base):
    """Who serves a rig now: one live server per rig id (``server.store.lease``). The lock
    itself is the database's (PostgreSQL's advisory lock) or the file system's (a SQLite data
    dir's lock file); this row says who holds it, for the refusal of a second server."""

    __tablename__ = "rig_lease"

    rig_id: Mapped[str] = mapped_column(sa.String(RIG_ID_LENGTH), primary_key=True)
    host: Mapped[str] = mapped_column(sa.String(255))
    """The machine the holder runs on."""
    port: Mapped[int | None] = mapped_column()
    """The port its console listens on (None: not serving HTTP, e.g. a calibration)."""
    pid: Mapped[int] = mapped_column()
    data_dir: Mapped[str] = mapped_column(sa.String(1000))
    """Where the holder keeps its biopsies' files."""
    since: Mapped[dt.datetime] = mapped_column()
    heartbeat_at: Mapped[dt.datetime] = mapped_column()
    """Refreshed every few seconds while the holder runs."""
