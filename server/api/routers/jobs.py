"""Servo jobs: start a repositioning, follow it (state, trace, events), stop it."""

from __future__ import annotations

import csv
import dataclasses
import io
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Depends, Header, Response, status
from fastapi.sse import EventSourceResponse, ServerSentEvent
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.api import schemas
from server.api.auth import Lims, LimsNow, Viewer
from server.api.deps import Ctx, DbSession, Id, Paging, WholeText, count, page_of
from server.api.openapi_doc import text_content
from server.api.problems import ProblemError, conflict, openapi_problem_responses, rig_busy
from server.services.events import JobEvent, read_stored_events
from server.services.lookups import load_biopsy, load_job, sample_segmentation
from server.services.meshes import RigBusyError
from server.services.runner import StartCancelled, on_stop_lane
from server.services.space import require_acquisition_space
from server.servo.session import build_reference
from server.store import repository as repo
from server.store.models import BiopsyRole, JobState, ServoJob

router = APIRouter(
    prefix="/api/v1", tags=["jobs"], responses=openapi_problem_responses(401, 403, 404, 422)
)
#: How long ``POST …/stop`` waits for the loop to end (one control step is at most ~2 s).
STOP_WAIT_S = 30.0
#: An upper bound of one trace row's bytes in the database (for the free-space check).
TRACE_ROW_BYTES = 4096


def job_out(job: ServoJob) -> schemas.Job:
    # The request's own settings (as the job ran them: defaults filled in); the internal
    # ones (the fast strategy's tuning, the estimate gate's bounds) at GET …/settings.
    asked = schemas.RepositionRequest.model_fields
    return schemas.Job(
        id=job.id,
        state=job.state,
        reason=job.reason,
        iteration=job.iteration,
        error=job.error,
        biopsy_id=job.reference_biopsy_id,
        followup_biopsy_id=job.followup_biopsy_id,
        params={k: v for k, v in job.params.items() if k in asked},
        created_at=job.created_at,
        started_at=job.started_at,
        ended_at=job.ended_at,
        created_by=job.created_by,
        rig_id=job.rig_id,
    )


@router.post(
    "/biopsies/{biopsy_id}/reposition",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=schemas.Job,
    responses=openapi_problem_responses(409),
)
def reposition_to_biopsy(
    biopsy_id: Id,
    ctx: Ctx,
    session: DbSession,
    user: Lims,
    response: Response,
    # Optional, and never null in the document (generators send nothing for "no body").
    body: Annotated[schemas.RepositionRequest, Body(default_factory=schemas.RepositionRequest)],
) -> schemas.Job:
    """Start a servo job that puts the sample back at this reference biopsy's pose: 202 and
    the job's ``Location``; follow it at ``…/events`` (or poll ``GET /jobs/{job_id}``). The
    defaults are the paper's gains and our tolerances; on convergence the job acquires a
    follow-up biopsy (``followup_biopsy_id``) unless ``acquire_followup`` is false. No body:
    all defaults. 409 while the rig is busy (``Retry-After``) or the hexapod is faulted.
    Role: lims."""
    estops_seen = ctx.runner.estops  # an emergency stop from here on: the job does not run
    biopsy = load_biopsy(session, biopsy_id)
    if biopsy.role is not BiopsyRole.REFERENCE:
        raise conflict(
            f"biopsy {biopsy.id} is a follow-up; reposition to its reference "
            f"{biopsy.reference_biopsy_id}",
            kind="not-a-reference",
        )
    rig = ctx.rig
    fault = rig.hexapod.fault
    if fault is not None:
        raise conflict(
            f"the hexapod is faulted ({fault}); an operator must clear the fault first "
            "(POST /api/v1/robot/clear-fault)",
            kind="hexapod-fault",
        )
    params = body.to_params()
    try:
        params.dt_s(rig.safety)  # the stability margin of this rig's calibration bound
    except ValueError as exc:
        raise ProblemError(
            422,
            f"{exc}. This rig's hand-eye calibration may be off by up to "
            f"{rig.safety.calibration_error_deg:g}°, so λΔt must stay below "
            f"{rig.safety.max_gain_step:.3g}: use smaller gains or a shorter control_step_s",
            kind="unstable-gains",
        ) from None
    # The follow-up C-scan and the trace (a few kB an iteration) are stored as the job goes.
    require_acquisition_space(
        ctx,
        what="a repositioning (its follow-up biopsy and trace)",
        extra_bytes=TRACE_ROW_BYTES * params.max_iterations,
    )
    tol_t_mm, tol_r_deg = params.tolerances()  # stored as in force, not as "default"
    params = dataclasses.replace(params, tol_t_mm=tol_t_mm, tol_r_deg=tol_r_deg)
    try:
        rig.try_claim("a servo job (starting)")
    except RigBusyError as exc:
        raise rig_busy(exc) from None
    job: ServoJob | None = None
    try:
        cloud = repo.open_biopsy_cloud(biopsy, ctx.data_dir)
        reference = build_reference(
            cloud.points_mm,
            method=params.method,
            params=sample_segmentation(biopsy.sample, reference=biopsy),
            T_oct_sample=biopsy.T_oct_sample,
        )
        job = repo.create_job(
            session,
            reference_biopsy=biopsy,
            params=params,
            created_by=user.actor,
            rig_id=rig.rig_id,
        )
        ctx.runner.start(
            job=job,
            reference=reference,
            reference_points_mm=cloud.points_mm,
            params=params,
            actor=user.actor,
            estops_seen=estops_seen,
        )
    except StartCancelled as exc:
        rig.release()
        assert job is not None
        repo.update_job_state(session, job, state=JobState.STOPPED, reason=str(exc))
        raise conflict(
            f"{exc} (it ended 'stopped'); clear the hexapod's fault (POST "
            "/api/v1/robot/clear-fault), then start it again",
            kind="emergency-stopped",
        ) from None
    except BaseException:
        rig.release()
        if job is not None:  # stored but never started: it must not stay queued
            repo.update_job_state(
                session, job, state=JobState.FAILED, reason="the job could not be started"
            )
        raise
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_out(job)


@router.get("/jobs", response_model=schemas.Page[schemas.Job])
def list_jobs(
    ctx: Ctx, session: DbSession, user: Viewer, paging: Paging, state: JobState | None = None
) -> dict[str, object]:
    """Servo jobs, newest first, optionally in one state. Role: viewer."""
    items = repo.list_jobs(session, state=state, offset=paging.offset, limit=paging.limit)
    held = ctx.runner.held_views()  # newer than the store while they run or end unrecorded
    items = [held.get(j.id, j) for j in items]
    where = [] if state is None else [ServoJob.state == state]
    return page_of(
        [job_out(j) for j in items], total=count(session, ServoJob, *where), paging=paging
    )


def _read_job(ctx: Ctx, job_id: int) -> ServoJob:
    """The runner's state of the job while it holds it, else the store's (blocking)."""
    held = ctx.runner.held(job_id)
    if held is not None:
        return held.view
    with ctx.db.session() as s:
        return load_job(s, job_id)


async def _current_job(ctx: Ctx, job_id: int) -> ServoJob:
    """``_read_job`` without a worker thread while the runner holds the job (its memory is
    read on the event loop), else in one (the store)."""
    held = ctx.runner.held(job_id)
    if held is not None:
        return held.view
    return await run_in_threadpool(_read_job, ctx, job_id)


@router.get("/jobs/{job_id}", response_model=schemas.Job)
async def get_job(job_id: Id, ctx: Ctx, user: Viewer) -> schemas.Job:
    """A job's state, iteration count and latest error (while it runs, or while the store
    cannot record its end, from the server's memory). Role: viewer."""
    return job_out(await _current_job(ctx, job_id))


@router.get("/jobs/{job_id}/settings", response_model=schemas.JobSettings)
async def get_job_settings(job_id: Id, ctx: Ctx, user: Viewer) -> schemas.JobSettings:
    """Advanced: every setting the job's loop ran with, the request's and the internal ones
    (the fast strategy's tuning, the estimate gate's bounds) that ``params`` leaves out.
    Role: viewer."""
    job = await _current_job(ctx, job_id)
    return schemas.JobSettings(job_id=job.id, settings=job.params)


_CSV_AXES = ("x", "y", "z")


def _csv(rows: list[Any]) -> str:
    stages = sorted({k for r in rows for k in r.timings})
    header = (
        ["iteration", "time_s", "rig_time_s", "n_points", "n_pca_points"]
        + [f"e_t{a}_mm" for a in _CSV_AXES]
        + [f"e_r{a}_deg" for a in _CSV_AXES]
        + [f"v_{a}_mm_s" for a in _CSV_AXES]
        + [f"w_{a}_deg_s" for a in _CSV_AXES]
        + ["q_X_mm", "q_Y_mm", "q_Z_mm", "q_U_deg", "q_V_deg", "q_W_deg"]
        + [f"T_{i}{j}" for i in range(3) for j in range(4)]
        + [f"{s}_s" for s in stages]
    )
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        T = np.asarray(r.T_oct_sample)[:3].ravel().tolist()
        timings = [r.timings.get(s, "") for s in stages]
        rig_s = r.extra.get("rig_time_s", "")
        counts = [r.n_points, r.extra.get("n_pca_points", "")]
        w.writerow(
            [r.iteration, r.time_s, rig_s, *counts, *r.error, *r.v_c, *r.robot_q, *T, *timings]
        )
    return out.getvalue()


@router.get(
    "/jobs/{job_id}/trace",
    response_model=schemas.Trace,
    responses={200: text_content("text/csv", "JSON, or CSV with format=csv")},
)
def get_job_trace(
    job_id: Id, ctx: Ctx, user: Viewer, format: Literal["json", "csv"] = "json"
) -> object:
    """The per-iteration trace (compute and rig time, pose, error, v_c, robot pose, points,
    stage timings) as JSON or CSV. Role: viewer."""
    held_rows = ctx.runner.trace(job_id)
    if held_rows is not None:
        job, rows = _read_job(ctx, job_id), held_rows
    else:
        with ctx.db.session() as session:
            job = load_job(session, job_id)
            rows = repo.get_trace(session, job)
    if format == "csv":
        return Response(
            _csv(rows),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="job-{job.id}-trace.csv"'},
        )
    return schemas.Trace(
        job_id=job.id,
        rows=[
            schemas.TraceRow(
                iteration=r.iteration,
                time_s=r.time_s,
                rig_time_s=r.extra.get("rig_time_s"),
                T_oct_sample=r.T_oct_sample,
                error=r.error,
                v_c=r.v_c,
                robot_q=r.robot_q,
                n_points=r.n_points,
                n_pca_points=r.extra.get("n_pca_points"),
                timings_s=r.timings,
                extra=r.extra,
            )
            for r in rows
        ],
    )


def _existing_job(job_id: Id, ctx: Ctx) -> int:
    if ctx.runner.held(job_id) is not None:
        return job_id
    # Its own short session: the stream may last minutes and must not hold a transaction.
    with ctx.db.session() as session:
        return load_job(session, job_id).id


@router.get(
    "/jobs/{job_id}/events",
    response_class=EventSourceResponse,
    responses={200: text_content("text/event-stream", "Server-Sent Events")},
)
async def stream_job_events(
    user: Viewer,  # first: authentication before the job lookup (no probing of ids)
    job_id: Annotated[int, Depends(_existing_job)],
    ctx: Ctx,
    last_event_id: Annotated[
        int | None,
        Header(
            alias="Last-Event-ID",
            ge=0,
            le=10**9,
            description="resume after this event id (what an EventSource sends on reconnecting)",
        ),
        WholeText,
    ] = None,
) -> AsyncIterator[ServerSentEvent]:
    """Server-Sent Events: ``state`` on every state change and ``iteration`` on every loop
    iteration, with increasing ids; send ``Last-Event-ID`` to resume after one. The stream of
    an ended job replays and ends. Role: viewer."""
    after = last_event_id or 0
    sub = ctx.events.subscribe(job_id)  # before reading the store: nothing falls between
    try:
        try:
            # The runner's buffer while it holds the job, else the store (which then has all).
            found = ctx.runner.events_after(job_id, after)
            if found is None:
                found = await run_in_threadpool(read_stored_events, ctx.db, job_id, after=after)
            job, stored = found
        except LookupError:
            yield ServerSentEvent(event="error", data={"detail": f"there is no job {job_id}"})
            return
        sent = after
        for ev in stored:
            yield _sse(ev)
            sent = ev.id
            if ev.terminal:
                return
        if job.state.terminal:
            return
        while True:
            ev = await sub.queue.get()
            if ev.id <= sent:
                continue
            yield _sse(ev)
            sent = ev.id
            if ev.terminal or sub.overflowed:
                return
    finally:
        ctx.events.unsubscribe(job_id, sub)


@router.post(
    "/jobs/{job_id}/stop", response_model=schemas.Job, responses=openapi_problem_responses(409)
)
async def stop_job(job_id: Id, ctx: Ctx, user: LimsNow) -> schemas.Job:
    """Stop a running job: the robot halts within one control step and the job ends
    ``stopped``; answers once it has. 409 when the job has already ended. The job this rig
    runs is stopped without waiting for the database (the audit is written after). Role:
    lims."""
    reason = f"stopped by {user.actor}"
    held = ctx.runner.held(job_id)
    # A flag and a halt, on the stop lane (a real controller's round trip): no worker needed.
    if (
        held is not None
        and not held.view.state.terminal
        and await on_stop_lane(ctx.runner.stop, job_id, reason=reason)
    ):

        def audit(session: Session) -> None:
            repo.audit(session, actor=user.actor, action="job.stop", target=f"job/{job_id}")

        ctx.writer.submit(audit, what=f"the stop of job {job_id}", give_up_after_s=600.0)
        await ctx.runner.wait_async(job_id, STOP_WAIT_S)
        # Memory while the runner holds it, else the store, which then has its end.
        return job_out(await _current_job(ctx, job_id))
    if held is not None and held.view.state.terminal:
        raise conflict(
            f"job {job_id} has already ended ({held.view.state.value})", kind="job-ended"
        )

    def end_in_store() -> ServoJob:
        # Queued or running in the store, but no loop runs it here: end it in the store.
        with ctx.db.session() as s:
            job = load_job(s, job_id)
            if job.state.terminal:
                raise conflict(
                    f"job {job_id} has already ended ({job.state.value})", kind="job-ended"
                )
            return repo.update_job_state(
                s, job, state=JobState.STOPPED, reason=reason, actor=user.actor
            )

    return job_out(await run_in_threadpool(end_in_store))


def _sse(event: JobEvent) -> ServerSentEvent:
    """A job's event on the wire (its data serialised once, for every stream)."""
    return ServerSentEvent(id=str(event.id), event=event.event, raw_data=event.wire_data)
