"""Servo jobs: start a repositioning, follow it (state, trace, events), stop it."""

from __future__ import annotations

import csv
import io
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Depends, Header, Query, Response, status
from fastapi.responses import RedirectResponse
from pydantic import TypeAdapter

from server.api import schemas
from server.api.auth import Lims, LimsNow, Viewer
from server.api.deps import Ctx, DbSession, Id, Paging, WholeText, page_of
from server.api.event_stream import JobEventStream
from server.api.openapi_doc import text_content
from server.api.problems import FieldError, ProblemError, openapi_problem_responses
from server.services import repositioning
from server.services.file_names import attachment, job_file_name
from server.services.lookups import load_biopsy
from server.servo.law import max_gain
from server.store.models import JobState, ServoJob

router = APIRouter(
    prefix="/api/v1", tags=["jobs"], responses=openapi_problem_responses(401, 403, 404, 422)
)


#: A stored remedy (``Replacement.to_json``, ``CoverTilt.to_json``) as its response model.
_REMEDY: TypeAdapter[schemas.Remedy | schemas.CoverRemedy] = TypeAdapter(schemas.AnyRemedy)


def job_out(job: ServoJob) -> schemas.Job:
    # The request's own settings (as the job ran them: defaults filled in); the internal
    # ones (the fast strategy's tuning, the estimate gate's bounds) at GET …/settings.
    asked = schemas.RepositionRequest.model_fields
    return schemas.Job(
        id=job.id,
        state=job.state,
        reason=job.reason,
        remedy=None if job.remedy is None else _REMEDY.validate_python(job.remedy),
        iteration=job.iteration,
        error=job.error,
        error_named=schemas.FeatureError.of(job.error),
        rig_time_s=job.rig_time_s,
        **_closeness(job.bound),
        site_tre_estimate_um=job.site_tre_estimate_um,
        biopsy_id=job.reference_biopsy_id,
        sample_id=job.sample_id,
        patient_id=job.patient_id,
        followup_biopsy_id=job.followup_biopsy_id,
        params={k: v for k, v in job.params.items() if k in asked},
        created_at=job.created_at,
        started_at=job.started_at,
        ended_at=job.ended_at,
        created_by=job.created_by,
        rig_id=job.rig_id,
        warnings=repositioning.job_warnings(job),
    )


def _closeness(bound: dict[str, Any] | None) -> dict[str, Any]:
    """The job's stored bound (``EndBound.to_json``) as its response fields."""
    if not bound:
        return {}
    return {
        "final_error_estimate": schemas.Closeness.model_validate(bound["final_error_estimate"]),
        "bound95": schemas.Closeness.model_validate(bound["bound95"]),
        "bound_scans": bound.get("n_scans"),
    }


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
    try:
        job = repositioning.start_repositioning(
            ctx,
            session,
            biopsy_id=biopsy_id,
            params=body.to_params(),
            actor=user.actor,
            notes=body.gain_notes(),
        )
    except repositioning.UnstableGains as exc:
        raise _unstable_problem(exc, body) from None
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_out(job)


def _unstable_problem(
    exc: repositioning.UnstableGains, body: schemas.RepositionRequest
) -> ProblemError:
    """The 422 ``unstable-gains`` with its two fields in ``errors``, in the form's words (λt
    or λr, and Δt): what each must be for the other as sent."""
    symbol = "λt" if exc.gain == "lambda_t" else "λr"
    g = max_gain(getattr(body.to_params(), exc.gain))
    # Only a Δt sent can be unstable: the default one is dead-beat for the larger gain.
    dt = body.control_step_s if body.control_step_s is not None else exc.dead_beat_s
    bound = f"{exc.bound:.3g}"
    errors = [
        FieldError(
            field=f"body.{exc.gain}",
            message=f"{symbol}·Δt = {g:g} x {dt:g} s = {g * dt:.3g}: must stay below {bound} "
            f"on this rig (its hand-eye calibration error bound): {symbol} below "
            f"{exc.bound / dt:.3g} (1/s) with Δt = {dt:g} s",
            type="unstable_gain",
        ),
        FieldError(
            field="body.control_step_s",
            message=f"must be below {exc.most_s:.3g} s with {symbol} = {g:g} ({symbol}·Δt "
            f"below {bound}); {exc.dead_beat_s:.3g} s is a dead-beat step",
            type="unstable_gain",
        ),
    ]
    return ProblemError(422, exc.detail, kind=exc.kind, errors=errors)


@router.get("/jobs", response_model=schemas.Page[schemas.Job])
def list_jobs(
    ctx: Ctx, session: DbSession, user: Viewer, paging: Paging, state: JobState | None = None
) -> dict[str, object]:
    """Servo jobs, newest first, optionally in one state. Role: viewer."""
    items, total = ctx.jobs.page(session, state=state, offset=paging.offset, limit=paging.limit)
    return page_of([job_out(j) for j in items], total=total, paging=paging)


@router.get("/jobs/{job_id}", response_model=schemas.Job)
async def get_job(job_id: Id, ctx: Ctx, user: Viewer) -> schemas.Job:
    """A job's state, iteration count and latest error (while it runs, or while the store
    cannot record its end, from the server's memory). Role: viewer."""
    return job_out(await ctx.jobs.view_async(job_id))


@router.get("/jobs/{job_id}/settings", response_model=schemas.JobSettings)
async def get_job_settings(job_id: Id, ctx: Ctx, user: Viewer) -> schemas.JobSettings:
    """Advanced: every setting the job's loop ran with, the request's and the internal ones
    (the fast strategy's tuning, the estimate gate's bounds) that ``params`` leaves out.
    Role: viewer."""
    job = await ctx.jobs.view_async(job_id)
    settings = {k: v for k, v in job.params.items() if k != repositioning.START_WARNINGS_KEY}
    return schemas.JobSettings(job_id=job.id, settings=settings)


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


#: The old ``?format=`` switch (one 200 with two content types: a generated client parsed
#: the CSV as JSON); kept working for existing clients that follow redirects, documented as
#: deprecated: the 200 stays JSON only.
_FORMAT_CSV_DEPRECATED = (
    "deprecated: 'csv' redirects (307) to GET /jobs/{job_id}/trace.csv, which answers the CSV "
    "(use that route: one content type per route)"
)


@router.get(
    "/jobs/{job_id}/trace",
    response_model=schemas.Trace,
    responses={
        307: {
            "description": "``format=csv`` (deprecated): the CSV is at ``Location``",
            "headers": {"Location": {"schema": {"type": "string"}}},
        }
    },
)
def get_job_trace(
    job_id: Id,
    ctx: Ctx,
    user: Viewer,
    format: Annotated[
        Literal["json", "csv"], Query(deprecated=True, description=_FORMAT_CSV_DEPRECATED)
    ] = "json",
) -> object:
    """The per-iteration trace (compute and rig time, pose, error, v_c, robot pose, points,
    stage timings); as CSV at ``…/trace.csv``. Role: viewer."""
    if format == "csv":
        ctx.jobs.require(job_id)  # a job that does not exist answers 404 here, not after a hop
        return RedirectResponse(f"/api/v1/jobs/{job_id}/trace.csv", status_code=307)
    job, rows = ctx.jobs.trace(job_id)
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


@router.get(
    "/jobs/{job_id}/trace.csv",
    response_class=Response,
    responses={200: text_content("text/csv", "the trace, one row per iteration (CSV)")},
)
def download_job_trace_csv(job_id: Id, ctx: Ctx, user: Viewer) -> Response:
    """The per-iteration trace as CSV, one row per iteration: ``time_s`` (compute seconds)
    beside ``rig_time_s`` (the rig's), the error (``e_tx_mm`` … ``e_rz_deg``), the twist, the
    robot pose, the estimated pose (``T_ij``), the points and each stage's seconds. Role:
    viewer."""
    return _trace_csv(job_id, ctx)


def _trace_csv(job_id: int, ctx: Ctx) -> Response:
    job, rows = ctx.jobs.trace(job_id)
    with ctx.db.session() as session:
        reference = load_biopsy(session, job.reference_biopsy_id)
        filename = job_file_name(job.id, reference, "trace", ".csv")
    return Response(_csv(rows), media_type="text/csv", headers=attachment(filename))


#: The stream's documentation: FastAPI's for its own SSE responses (``itemSchema``: an event's
#: fields), which this route's ``JobEventStream`` answers the same bytes as.
SSE_CONTENT = text_content("text/event-stream", "Server-Sent Events")
SSE_CONTENT["content"]["text/event-stream"]["itemSchema"] = {
    "type": "object",
    "properties": {
        "data": {"type": "string"},
        "event": {"type": "string"},
        "id": {"type": "string"},
        "retry": {"type": "integer", "minimum": 0},
    },
}


def _existing_job(job_id: Id, ctx: Ctx) -> int:
    return ctx.jobs.require(job_id)


@router.get(
    "/jobs/{job_id}/events",
    response_class=JobEventStream,
    responses={200: SSE_CONTENT},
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
) -> JobEventStream:
    """Server-Sent Events: ``state`` on every state change and ``iteration`` on every loop
    iteration, with increasing ids (the terminal ``state`` carries the job's ``bound``:
    ``final_error_estimate`` and ``bound95`` in µm and deg, ``n_scans``); send
    ``Last-Event-ID`` to resume after one. The stream of
    an ended job replays and ends. A generated client reads a response whole, so its call
    returns when the job ends: follow it as it runs with a streaming HTTP client (Python:
    ``examples/octservo_sse.py``, httpx). Role: viewer."""
    # Each event's frame is built once for every stream (``server.api.event_stream``).
    return JobEventStream(ctx.jobs.follow(job_id, after=last_event_id or 0), job_id=job_id)


@router.post(
    "/jobs/{job_id}/stop", response_model=schemas.Job, responses=openapi_problem_responses(409)
)
async def stop_job(job_id: Id, ctx: Ctx, user: LimsNow) -> schemas.Job:
    """Stop a running job: the robot halts within one control step and the job ends
    ``stopped``; answers once it has. 409 when the job has already ended. The job this rig
    runs is stopped without waiting for the database (the audit is written after). Role:
    lims."""
    return job_out(await repositioning.stop_job(ctx, job_id, actor=user.actor))
