"""Storage faults in words: a full disk, a read-only store, a store that cannot be reached.

``storage_fault(exc)`` tells whether an exception (``OSError``, a SQLAlchemy/SQLite error)
is one of them and describes it in a sentence that names no server path (what a viewer may
read in a job's ``reason`` or a problem's ``detail``); the API maps ``no-space`` to 507 and
the others to 503.
"""

from __future__ import annotations

import dataclasses
import errno
from typing import Literal

import sqlalchemy.exc as sa_exc

FaultKind = Literal["no-space", "read-only", "unavailable"]

_NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_READ_ONLY_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})
_UNAVAILABLE_ERRNOS = frozenset({errno.EIO, errno.ENXIO, errno.ENODEV, errno.ESTALE})
# SQLite's messages (sqlite3.OperationalError), as the DB-API passes them on.
_SQLITE_NO_SPACE = ("database or disk is full", "disk is full")
_SQLITE_READ_ONLY = ("readonly database", "read-only", "unable to open database file")
_SQLITE_UNAVAILABLE = ("disk i/o error", "database is locked")

WHAT_TO_DO: dict[FaultKind, str] = {
    "no-space": (
        "free disk space: an admin can delete old biopsies (DELETE /api/v1/biopsies/{id}) "
        "or the data disk can be cleared of other files"
    ),
    "read-only": (
        "the data dir must be writable again (check the disk's mount and the permissions), "
        "then retry"
    ),
    "unavailable": "retry shortly; if it persists, the administrator must check the data disk",
}


@dataclasses.dataclass(frozen=True)
class StorageFault:
    """What went wrong with the store, in words and without a server path."""

    kind: FaultKind
    summary: str
    """E.g. "the data disk is full"."""

    @property
    def status(self) -> int:
        return 507 if self.kind == "no-space" else 503

    @property
    def advice(self) -> str:
        return WHAT_TO_DO[self.kind]

    def sentence(self, what: str) -> str:
        """``what`` ("the biopsy could not be stored") because of this fault, and what to do."""
        return f"{what}: {self.summary}; {self.advice}"


NO_SPACE = StorageFault("no-space", "the data disk is full")
READ_ONLY = StorageFault("read-only", "the data store is read-only")
UNAVAILABLE = StorageFault("unavailable", "the data store cannot be read or written now")
DATABASE_DOWN = StorageFault("unavailable", "the database does not answer")


def _from_message(message: str) -> StorageFault | None:
    text = message.lower()
    if any(m in text for m in _SQLITE_NO_SPACE):
        return NO_SPACE
    if any(m in text for m in _SQLITE_READ_ONLY):
        return READ_ONLY
    if any(m in text for m in _SQLITE_UNAVAILABLE):
        return UNAVAILABLE
    return None


def storage_fault(exc: BaseException | None) -> StorageFault | None:
    """The storage fault ``exc`` (or an exception it was raised from) stands for, else None."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, sa_exc.TimeoutError):  # the connection pool is exhausted
            return UNAVAILABLE
        if isinstance(exc, sa_exc.DBAPIError) and exc.orig is not None:
            found = _from_message(str(exc.orig))
            if found is not None:
                return found
            if isinstance(exc, (sa_exc.OperationalError, sa_exc.InterfaceError)):
                return DATABASE_DOWN  # a server gone (psycopg: refused, closed, terminated)
        if isinstance(exc, sa_exc.DisconnectionError):
            return DATABASE_DOWN
        if isinstance(exc, OSError) and exc.errno is not None:
            if exc.errno in _NO_SPACE_ERRNOS:
                return NO_SPACE
            if exc.errno in _READ_ONLY_ERRNOS:
                return READ_ONLY
            if exc.errno in _UNAVAILABLE_ERRNOS:
                return UNAVAILABLE
        if type(exc).__module__ == "sqlite3":  # sqlite3.OperationalError, not wrapped
            found = _from_message(str(exc))
            if found is not None:
                return found
        exc = exc.__cause__ or exc.__context__
    return None


def safe_reason(what: str, exc: BaseException) -> str:
    """A job's ``reason`` for ``exc``: the storage fault in words, else the exception's type;
    never its message (an ``OSError``'s names a server path)."""
    fault = storage_fault(exc)
    if fault is not None:
        return fault.sentence(what)
    return f"{what} ({type(exc).__name__})"
