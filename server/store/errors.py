"""Errors of the sessions store; the API maps them to HTTP problems (404, 409, 503)."""

from __future__ import annotations

from server.core.files import StoreIntegrityError

__all__ = [
    "ConflictError",
    "FilesNotHereError",
    "ImmutableBiopsyError",
    "JobStateError",
    "NotFoundError",
    "StoreError",
    "StoreIntegrityError",
]


class StoreError(Exception):
    """Base of the store's own errors."""


class NotFoundError(StoreError, LookupError):
    """No such row."""


class ConflictError(StoreError, ValueError):
    """The request conflicts with what is stored (a duplicate, an object still in use, …)."""


class JobStateError(ConflictError):
    """A servo job cannot go from its current state to the one asked for."""


class ImmutableBiopsyError(StoreError, RuntimeError):
    """Something tried to change a stored biopsy; biopsies are never overwritten."""


class FilesNotHereError(StoreIntegrityError):
    """A biopsy's files are not in this server's data dir (nor in an archive it reads): they
    are where the server that stored them keeps them."""

    def __init__(self, message: str, *, biopsy_id: int, rig_id: str) -> None:
        super().__init__(message)
        self.biopsy_id, self.rig_id = biopsy_id, rig_id
