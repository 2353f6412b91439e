"""The use cases' refusals, in words a person can act on. The API answers each as a problem
document (``server.api.problems``): the class is its HTTP status, ``kind`` its ``type``;
nothing here knows HTTP. A rig that is busy raises ``server.rigs.RigBusyError`` (409
``rig-busy``, with a ``Retry-After``, there too)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = [
    "Conflict",
    "DeviceFailure",
    "InsufficientStorage",
    "NotFound",
    "ServiceError",
    "StorageRefused",
    "Unprocessable",
]


class ServiceError(Exception):
    """A use case refused, or could not be done; the base of the kinds below."""

    def __init__(
        self,
        detail: str,
        *,
        kind: str,
        retry_after_s: int | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        """What went wrong and what to do, in words."""
        self.kind = kind
        """The kind of refusal (a problem's ``type``, without its prefix)."""
        self.retry_after_s = retry_after_s
        """How long to wait before trying again, when waiting helps."""
        self.extra = dict(extra or {})
        """Facts beside the words (JSON values; a problem's extension members)."""


class NotFound(ServiceError):
    """No such thing (404)."""

    @classmethod
    def of(cls, what: str, ident: object) -> NotFound:
        return cls(f"there is no {what} {ident}", kind="not-found")


class Conflict(ServiceError):
    """Not now, or not with what is there: a follow-up asked for a reference, a faulted
    hexapod, a job that has ended (409)."""


class Unprocessable(ServiceError):
    """The request cannot be carried out as given: gains the rig cannot take, a pose out of
    view (422)."""


class DeviceFailure(ServiceError):
    """A device failed or could not confirm what it was told (503)."""


class StorageRefused(ServiceError):
    """Refused before anything acts, because the store could not record it or keep what it
    makes: a read-only data dir, an audit that cannot be written (503)."""


class InsufficientStorage(ServiceError):
    """The data disk has too little room for what the use case would store (507)."""
