"""``/healthz`` and ``/readyz`` for a process supervisor (systemd, Kubernetes, a load balancer).

- ``/healthz`` (liveness): the process answers HTTP. Restart it when this fails.
- ``/readyz`` (readiness): the database answers ``SELECT 1``, the data dir (and the archive,
  with ``--store-url``) takes a write, and the rig's scanner and hexapod are connected. 200
  with each check ``ok``, else 503 with each failing check's one-line reason; send no work
  (a LIMS, a load balancer) while it is 503. A faulted hexapod is *ready* (an operator
  clears it through the API) and says so under ``rig``.

Neither needs a token: a supervisor has none. So the reasons name no URL, host or path
(the server's log has the details).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from server.api.deps import Ctx
from server.services.settings import VERSION
from server.store.archive import archive_for
from server.store.health import database_problem, store_problem

log = logging.getLogger("octservo.api")
router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict[str, str]:
    """Liveness: the server is up. No token needed."""
    return {"status": "ok", "version": VERSION}


def _checks(ctx: Any) -> dict[str, str]:
    checks: dict[str, str] = {}
    why = database_problem(ctx.db.engine)
    if why is not None:
        log.warning("readiness: %s", why)
    checks["database"] = "ok" if why is None else "the database does not answer"
    why = store_problem(ctx.settings.data_dir, archive_for(ctx.settings.data_dir))
    if why is not None:
        log.warning("readiness: %s", why)
        # The archive's words name its URL; the data dir's only a folder of it (no path).
        checks["store"] = "the archive cannot be written" if why.startswith("the store") else why
    else:
        checks["store"] = "ok"
    rig = ctx.rig
    down = [
        name
        for name, device in (("scanner", rig.scanner), ("hexapod", rig.hexapod))
        if not _connected(device)
    ]
    checks["rig"] = "ok" if not down else f"not connected: {', '.join(down)}"
    return checks


def _connected(device: Any) -> bool:
    try:
        return bool(device.connected)
    except Exception:
        return False


@router.get(
    "/readyz",
    responses={503: {"description": "not ready: the failing checks say why"}},
)
async def readyz(ctx: Ctx) -> JSONResponse:
    """Readiness: database reachable, store writable, rig connected. No token needed."""
    checks = await run_in_threadpool(_checks, ctx)
    ready = all(v == "ok" for v in checks.values())
    body: dict[str, Any] = {"status": "ready" if ready else "not ready", "checks": checks}
    hexapod_fault = _fault(ctx.rig.hexapod)
    if hexapod_fault is not None:
        body["hexapod_fault"] = hexapod_fault
    body["rig_id"] = ctx.rig.rig_id
    return JSONResponse(body, status_code=200 if ready else 503)


def _fault(hexapod: Any) -> str | None:
    try:
        fault = hexapod.fault
    except Exception:
        return "unknown"
    return None if fault is None else str(fault)[:200]
