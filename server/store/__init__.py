"""The sessions store (SPEC §5): SQL metadata through SQLAlchemy 2, bulk files beside it.

``open_database(data_dir)`` opens (creating and migrating) the database; the functions in
``server.store.repository`` read and write it; C-scans are OME-Zarr (``volumes``), clouds
binary PLY (``clouds``), both written atomically with their SHA-256 recorded (``files``).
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
    "StoreError",
    "StoreIntegrityError",
    "TokenRole",
    "TraceRow",
    "mark_interrupted_jobs",
    "open_database",
]
