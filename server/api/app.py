"""The FastAPI application factory (`octservo serve`).

The lifespan opens the sessions store, marks jobs an earlier process of this rig left running
as ``interrupted`` (or the end it reached and could not record; other rigs' jobs on a shared
database are theirs), sweeps leftover files, holds the disk reserve, loads the token cache,
connects the rig (its rig file's, else the implicit simulated rig ``sim``; or takes the one
``create_app`` was given) and starts the viser scene; on shutdown it stops a running job
cleanly (``stopped``) before closing everything, the rig last.
"""

from __future__ import annotations

import asyncio
import logging
import os
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from server.api.auth import TokenCache, install_log_redaction
from server.api.body_check import check_body
from server.api.browser import SameOriginMiddleware, SecurityHeadersMiddleware
from server.api.connections import ConnectionLimits, fd_limit
from server.api.console import install_console
from server.api.deps import AppContext, refuse_repeated_query
from server.api.inflight import InFlightLimitMiddleware
from server.api.job_reads import HeldJobReads
from server.api.middleware import (
    BodyLimitMiddleware,
    HeaderLimitMiddleware,
    IdempotencyMiddleware,
)
from server.api.openapi_doc import TAGS, build_openapi, operation_id
from server.api.problems import UnhandledErrorMiddleware, install_problem_handlers
from server.api.routers import (
    admin,
    biopsies,
    calibration,
    health,
    jobs,
    patients,
    robot,
    sim,
    sites,
    system,
)
from server.api.storage_faults import install_storage_fault_handlers
from server.core.files import atomic_write_bytes
from server.rigs import Rig, connect_rig
from server.services.events import Broadcaster
from server.services.meshes import MeshLibrary
from server.services.metrics import Metrics
from server.services.runner import JobRunner
from server.services.scene import LiveScene
from server.services.scene_seed import show_newest_reference
from server.services.settings import VERSION, Settings
from server.store import repository as repo
from server.store.archive import attach as attach_archive
from server.store.archive import open_archive
from server.store.db import Database, mark_interrupted_jobs, open_database
from server.store.lease import Holder, RigLease, acquire_rig_lease
from server.store.models import TokenRole
from server.store.pending import (
    AUDIT_DIR,
    forget_pending_end,
    pending_ends,
    replay_pending_audits,
)
from server.store.space import SpaceReserve
from server.store.stop_journal import StopJournal, journal_for
from server.store.stop_journal import attach as attach_stop_journal
from server.store.writer import StoreWriter

__all__ = ["ADMIN_TOKEN_FILE", "Settings", "bootstrap_admin_token", "create_app"]

log = logging.getLogger("octservo.api")
ADMIN_TOKEN_FILE = "admin-token"


def bootstrap_admin_token(settings: Settings) -> str | None:
    """On a data dir without tokens: issue an admin token, keep it in
    ``<data-dir>/admin-token`` (mode 0600) and return it (to print once); else None."""
    data_dir = Path(settings.data_dir)
    with open_database(data_dir, settings.database_url) as db, db.session() as session:
        if repo.list_tokens(session, include_revoked=True):
            return None
        secret = repo.create_token(session, name="admin", role=TokenRole.ADMIN, actor="octservo")
    path = data_dir / ADMIN_TOKEN_FILE
    old_umask = os.umask(0o077)  # the file never exists with wider permissions
    try:
        atomic_write_bytes(path, (secret + "\n").encode(), overwrite=True)
    finally:
        os.umask(old_umask)
    os.chmod(path, 0o600)
    return secret


#: The interpreter's thread switch interval while the app runs (see ``lifespan``).
GIL_SWITCH_INTERVAL_S = 0.0005


def _start(
    settings: Settings,
    loop: asyncio.AbstractEventLoop,
    rig: Rig | None,
    lease: RigLease | None,
) -> AppContext:
    data_dir = Path(settings.data_dir)
    rig_id = rig.rig_id if rig is not None else settings.rig_id
    db = open_database(data_dir, settings.database_url)
    own_lease = lease is None
    try:
        if lease is None:  # ``serve`` takes it before it connects the rig; an app alone, here
            holder = Holder.this_process(port=settings.port, data_dir=data_dir)
            lease = acquire_rig_lease(db, rig_id, holder)
        return _build(settings, loop, rig, lease, db)
    except BaseException:
        if own_lease and lease is not None:
            lease.release()
        db.close()
        raise


def _build(
    settings: Settings,
    loop: asyncio.AbstractEventLoop,
    rig: Rig | None,
    lease: RigLease,
    db: Database,
) -> AppContext:
    """The context of a server that holds its rig's lease: only it ends that rig's jobs."""
    data_dir = Path(settings.data_dir)
    attach_archive(data_dir, open_archive(settings.store_url))
    _recover(db, data_dir, rig_id=lease.rig_id)
    attach_stop_journal(data_dir, _stop_journal(data_dir))
    reserve = SpaceReserve(data_dir)
    reserve.ensure()
    tokens = TokenCache(db)
    tokens.start()
    writer = StoreWriter(db.private_sessionmaker(), reserve=reserve)
    if rig is None:
        rig = connect_rig(settings.rig_config(), data_dir=data_dir)
    port = settings.viser_port
    scene = None if port is None else _live_scene(settings, port=port, rig=rig, db=db)
    events = Broadcaster(loop)
    metrics = Metrics(db, rig_id=rig.rig_id, rig_file=rig.config_path)
    metrics.watch(hexapod=rig.hexapod, scanner=rig.scanner, writer=writer)
    runner = JobRunner(
        db=db,
        rig=rig,
        data_dir=data_dir,
        events=events,
        metrics=metrics,
        scene=scene,
        writer=writer,
        reserve=reserve,
    )
    return AppContext(
        settings=settings,
        db=db,
        rig=rig,
        events=events,
        metrics=metrics,
        runner=runner,
        meshes=MeshLibrary(data_dir / "meshes"),
        tokens=tokens,
        writer=writer,
        reserve=reserve,
        scene=scene,
        lease=lease,
    )


def _recover(db: Database, data_dir: Path, *, rig_id: str) -> None:
    """What an earlier process left: its jobs' ends (kept in files while the database was
    down, else the jobs marked interrupted), its audit entries kept locally, files no row
    references."""
    ended = pending_ends(data_dir)
    with db.session() as session:
        n = mark_interrupted_jobs(session, actor="octservo", ended=ended, rig_id=rig_id)
        sweep = repo.sweep_orphan_files(session, data_dir=data_dir, actor="octservo")
        replayed = replay_pending_audits(session, data_dir)
    if replayed:
        log.warning("wrote %d audit entries kept locally while the database was down", replayed)
    for job_id in ended:
        forget_pending_end(data_dir, job_id)
    if n:
        log.warning(
            "%d servo job(s) of rig %s left running by an earlier process are now ended", n, rig_id
        )
    if sweep.count:
        log.warning("removed %d leftover file(s) of %d bytes", sweep.count, sweep.n_bytes)


def _stop_journal(data_dir: Path) -> StopJournal | None:
    """The stops' audit journal, made before the first stop (None: the stops' entries take
    files of their own, as the disk allows)."""
    try:
        return StopJournal(data_dir, folder=AUDIT_DIR)
    except OSError:
        log.error("could not make the stop journal; stops keep their audit in files", exc_info=True)
        return None


def _live_scene(settings: Settings, *, port: int, rig: Rig, db: Database) -> LiveScene:
    """The 3D view on ``port``: the platform, and a cloud before the first acquisition (the
    rig's newest reference, framed)."""
    scene = LiveScene(
        port=port,
        fov_mm=rig.preset.fov_mm,
        max_points=settings.max_scene_points,
    )
    scene.show_platform(rig.T_oct_base_estimate @ rig.hexapod.T_base_platform())
    show_newest_reference(scene, db=db, data_dir=Path(settings.data_dir), rig_id=rig.rig_id)
    return scene


def _stop(ctx: AppContext) -> None:
    try:
        ctx.runner.shutdown(timeout_s=ctx.settings.shutdown_timeout_s)
        ctx.writer.close(timeout_s=ctx.settings.shutdown_timeout_s)
    finally:
        try:
            ctx.tokens.close()
            if ctx.scene is not None:
                ctx.scene.close()
            ctx.db.close()
            attach_archive(ctx.settings.data_dir, None)
            journal = journal_for(ctx.settings.data_dir)
            attach_stop_journal(ctx.settings.data_dir, None)
            if journal is not None:
                journal.close()
        finally:
            ctx.rig.close()  # after the job: an emulator outlives the hexapod's last stop
            if ctx.lease is not None:
                ctx.lease.release()  # last: the rig is let go of before another may take it


DESCRIPTION = """\
Repositions a biological sample under an OCT scanner at the 6-DoF pose of an earlier 3D
optical biopsy (PCA-based visual servoing). Lengths in mm, angles in degrees; poses are
`T_a_b` 4x4 matrices or table2.json's 6-vector (t mm, θu deg). Errors are RFC 9457
`application/problem+json`. Send `Authorization: Bearer <token>`; roles viewer < lims <
operator < admin. POSTs honour `Idempotency-Key`; a 201 or 202 names its resource in
`Location`; a 409 `rig-busy`, a 429 or a recoverable 503 says when to retry in `Retry-After`.
Every list is newest first, paged with `offset` and `limit`. A body that is not JSON, or one
sent to a route that takes none, is refused (400, 415 or 422). Types are strict: a number is
a JSON number (not "1", not true), a whole number is written without a fraction (2, not 2.0:
JSON Schema's integer takes both, this API the first), a boolean is true or false; in a
path or a query, a whole number is its digits and a boolean `true` or `false`. OPTIONS is not
a method of this same-origin API (a 405 with the path's methods in `Allow`)."""


def _lifespan(
    settings: Settings, *, rig: Rig | None, lease: RigLease | None
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The app's lifespan: its context started (``_start``) before it serves, stopped after."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_redaction()  # after uvicorn configured its loggers
        loop = asyncio.get_running_loop()
        ctx = await run_in_threadpool(_start, settings, loop, rig, lease)
        app.state.ctx = ctx
        # The servo loop's thread holds the GIL between numpy calls; the event loop's thread
        # waits for it a switch interval at a time (5 ms by default), several times a request.
        # 0.5 ms: GET /jobs/{id} at 50/s beside 20 SSE clients and a full-preset job, p99 80 ms
        # -> 20 ms on the 2-core machine (octservo bench api); the loop's period under that
        # load moved by +6-18 % in either setting there (2 ms measured alike: not resolvable).
        interval = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        try:
            yield
        finally:
            sys.setswitchinterval(interval)
            await asyncio.to_thread(_stop, ctx)

    return lifespan


def _add_middleware(app: FastAPI, settings: Settings, limits: ConnectionLimits) -> None:
    """The request guards around the routes (``middleware``, ``inflight``, ``job_reads``)."""
    # Added innermost first: headers → errors → requests in flight (the stop lane aside) →
    # header limits → same origin → body limit → idempotency → held jobs' reads (GET
    # /jobs/{id} while the runner holds it) → routes (whose first dependency checks the body).
    app.add_middleware(HeldJobReads)
    app.add_middleware(IdempotencyMiddleware)
    app.add_middleware(
        BodyLimitMiddleware,
        default_bytes=settings.max_json_bytes,
        limits={"/api/v1/sim/meshes": settings.max_upload_bytes},
    )
    app.add_middleware(SameOriginMiddleware, always={system.LOGIN_URL})
    app.add_middleware(HeaderLimitMiddleware)
    app.add_middleware(
        InFlightLimitMiddleware,
        per_peer=limits.per_peer_in_flight,
        total=limits.total_in_flight,
    )
    app.add_middleware(UnhandledErrorMiddleware)
    app.add_middleware(SecurityHeadersMiddleware)


def create_app(
    settings: Settings | None = None,
    *,
    rig: Rig | None = None,
    lease: RigLease | None = None,
    limits: ConnectionLimits | None = None,
) -> FastAPI:
    """The app; ``rig``: an already connected rig to drive (``serve`` connects it first, to
    report a device that cannot be reached before anything starts), which the app closes
    when it stops; else the lifespan connects ``settings.rig_config()``. ``lease``: the rig's
    lease (``serve`` takes it before connecting the rig), released when the app stops; else
    the lifespan takes it (``RigLeaseHeld`` when another server holds the rig). ``limits``:
    its requests in flight (default: what this process's file-descriptor limit allows)."""
    settings = settings or Settings()
    limits = limits or ConnectionLimits.for_fd_limit(fd_limit())
    app = FastAPI(
        title="octservo",
        version=VERSION,
        description=DESCRIPTION,
        docs_url=None,
        redoc_url=None,
        lifespan=_lifespan(settings, rig=rig, lease=lease),
        openapi_tags=TAGS,
        generate_unique_id_function=operation_id,
        dependencies=[Depends(check_body), Depends(refuse_repeated_query)],
    )
    app.state.settings = settings
    install_problem_handlers(app)
    install_storage_fault_handlers(app)
    _add_middleware(app, settings, limits)
    for module in (system, health, robot, patients, biopsies, sites, jobs, sim, admin, calibration):
        app.include_router(module.router)
    app.mount(system.SWAGGER_URL, StaticFiles(directory=system.SWAGGER_DIR), name="swagger-ui")
    install_console(app)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]  # FastAPI's documented way to extend its document
    return app
