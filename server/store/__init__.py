"""The sessions store (SPEC §5): SQL metadata through SQLAlchemy 2, bulk files beside it.

``open_database(data_dir)`` opens (creating and migrating) the database; the functions in
``server.store.repository`` read and write it (patients and samples, biopsies and their
files in modules of their own), ``StoreWriter`` writes a job's rows in order off the servo
loop's thread; C-scans are OME-Zarr (``server.devices.files.omezarr``), clouds binary PLY
(``clouds``), both written atomically with their SHA-256 recorded; the S3 archive
(``archive``), the audit (``audit``), the rig lease (``lease``).

May import: ``server.estimation``, ``server.devices``, ``server.geometry``, ``server.core``.
Never the servo loop, the rigs, the application layer or the API.
"""

from __future__ import annotations

from server.store import idempotency  # noqa: F401  (its model belongs to Base.metadata)
from server.store.db import Database, mark_interrupted_jobs, open_database
from server.store.errors import (
    ConflictError,
    ImmutableBiopsyError,
    JobStateError,
    NotFoundError,
    StoreError,
    StoreIntegrityError,
)
from server.store.models import (
    ApiToken,
    AuditEvent,
    Base,
    Biopsy,
    BiopsyRole,
    JobState,
    Patient,
    Sample,
    ServoJob,
    Site,
    TokenRole,
    TraceRow,
)

__all__ = [
    "ApiToken",
    "AuditEvent",
    "Base",
    "Biopsy",
    "BiopsyRole",
    "ConflictError",
    "Database",
    "ImmutableBiopsyError",
    "JobState",
    "JobStateError",
    "NotFoundError",
    "Patient",
    "Sample",
    "ServoJob",
    "Site",
    "StoreError",
    "StoreIntegrityError",
    "TokenRole",
    "TraceRow",
    "mark_interrupted_jobs",
    "open_database",
]
