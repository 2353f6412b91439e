"""Storage errors as problem documents: a full disk is 507, a read-only or unreachable store
503, each with a sentence that says what to do; never a bare 500, and never a server path
for anyone but an admin (the OS's own words, path included, are appended for them)."""

from __future__ import annotations

import logging

import sqlalchemy.exc as sa_exc
from fastapi import FastAPI, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from server.api.problems import problem_response
from server.store.errors import FilesNotHereError, StoreIntegrityError
from server.store.faults import storage_fault
from server.store.lease import holder_words, lease_holder
from server.store.models import TokenRole

log = logging.getLogger("octservo.api")
RETRY_AFTER_S = 10


async def _on_storage_error(request: Request, exc: Exception) -> Response:
    fault = storage_fault(exc)
    if fault is None:
        raise exc  # not a storage fault: the outermost guard answers 500 and logs it
    log.warning("%s %s: %s (%r)", request.method, request.url.path, fault.summary, exc)
    detail = fault.sentence(f"{request.method} {request.url.path} could not be done")
    principal = getattr(request.state, "principal", None)
    if principal is not None and principal.role is TokenRole.ADMIN:
        said = exc.orig if isinstance(exc, sa_exc.DBAPIError) else exc
        detail += f" (the system said: {said})"
    headers = {} if fault.kind == "no-space" else {"Retry-After": str(RETRY_AFTER_S)}
    return problem_response(
        request.url.path, fault.status, detail, kind=f"storage-{fault.kind}", headers=headers
    )


def _where_files_are(request: Request, exc: FilesNotHereError) -> tuple[int, str]:
    """The status and the words for a biopsy whose files this server does not have."""
    ctx = request.app.state.ctx
    if exc.rig_id == ctx.rig.rig_id:
        return 503, (
            f"biopsy {exc.biopsy_id}'s files are missing from this server's data dir, though "
            f"it was taken on this rig ({exc.rig_id!r}): restore them from a backup (or the "
            "archive), then retry"
        )
    try:
        row = lease_holder(ctx.db, exc.rig_id)
    except Exception:  # the words below still say where to look
        row = None
    where = (
        f"kept by the server of rig {exc.rig_id!r}: {holder_words(row)}"
        if row is not None
        else f"kept by the server that drives rig {exc.rig_id!r} (not running now)"
    )
    return 409, (
        f"biopsy {exc.biopsy_id} was taken on rig {exc.rig_id!r} and its files are {where}, "
        f"not in this server's data dir (rig {ctx.rig.rig_id!r}): work with it on that server, "
        "or let the rigs share biopsies through an archive (serve --store-url s3://…)"
    )


async def _on_files_not_here(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, FilesNotHereError)
    status, detail = await run_in_threadpool(_where_files_are, request, exc)
    return problem_response(request.url.path, status, detail, kind="files-elsewhere")


async def _on_integrity(request: Request, exc: Exception) -> Response:
    log.error("stored data failed its integrity check: %s", exc)
    return problem_response(
        request.url.path,
        503,
        "a stored file does not match its recorded SHA-256 (it was changed or damaged); the "
        "administrator must restore it from a backup",
        kind="integrity",
    )


def install_storage_fault_handlers(app: FastAPI) -> None:
    for exc_class in (OSError, sa_exc.DBAPIError, sa_exc.TimeoutError):
        app.add_exception_handler(exc_class, _on_storage_error)
    app.add_exception_handler(FilesNotHereError, _on_files_not_here)
    app.add_exception_handler(StoreIntegrityError, _on_integrity)
