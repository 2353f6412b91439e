"""Servo jobs and their per-iteration traces."""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Iterable, Mapping
from typing import Any

import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.engine import CursorResult
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.jsonable import float_list, to_jsonable
from server.store.audit import add_audit, commit, insert_audited, page
from server.store.errors import ConflictError, JobStateError, NotFoundError
from server.store.models import (
    DEFAULT_RIG_ID,
    Biopsy,
    BiopsyRole,
    JobState,
    Sample,
    ServoJob,
    TraceRow,
    utcnow,
)

# Allowed job transitions; a terminal state never changes again.
_NEXT_STATES: dict[JobState, frozenset[JobState]] = {
    JobState.QUEUED: frozenset(
        {JobState.RUNNING, JobState.FAILED, JobState.STOPPED, JobState.INTERRUPTED}
    ),
    JobState.RUNNING: frozenset(
        {
            JobState.CONVERGED,
            JobState.SETTLED,
            JobState.FAILED,
            JobState.STOPPED,
            JobState.INTERRUPTED,
        }
    ),
}


def create_job(
    session: Session,
    *,
    reference_biopsy: Biopsy,
    params: Mapping[str, Any] | Any,
    created_by: str,
    rig_id: str = DEFAULT_RIG_ID,
) -> ServoJob:
    """A queued servo job on the rig ``rig_id`` to reposition to ``reference_biopsy``'s pose
    (acquired on any rig). ``params`` is a mapping or a dataclass (the loop's ServoParams)."""
    if reference_biopsy.role is not BiopsyRole.REFERENCE:
        raise ValueError(f"biopsy {reference_biopsy.id} is a follow-up, not a reference")
    job = ServoJob(
        reference_biopsy_id=reference_biopsy.id,
        sample_id=reference_biopsy.sample_id,
        # The column, not the relationship: the biopsy may come from another session.
        patient_id=session.scalar(
            sa.select(Sample.patient_id).where(Sample.id == reference_biopsy.sample_id)
        ),
        params=to_jsonable(params),
        state=JobState.QUEUED,
        iteration=0,
        created_at=utcnow(),
        created_by=created_by,
        rig_id=rig_id,
    )
    insert_audited(
        session,
        job,
        actor=created_by,
        action="job.create",
        kind="job",
        detail={"reference_biopsy_id": reference_biopsy.id},
        rig_id=rig_id,
    )
    return job


def get_job(session: Session, job_id: int) -> ServoJob | None:
    return session.get(ServoJob, job_id)


def list_jobs(
    session: Session,
    *,
    state: JobState | str | None = None,
    reference_biopsy: Biopsy | None = None,
    rig_id: str | None = None,
    offset: int = 0,
    limit: int = 100,
) -> list[ServoJob]:
    """Jobs, newest first; of one rig when ``rig_id`` is given."""
    offset, limit = page(offset, limit)
    q = sa.select(ServoJob).order_by(ServoJob.id.desc()).offset(offset).limit(limit)
    if rig_id is not None:
        q = q.where(ServoJob.rig_id == rig_id)
    if state is not None:
        q = q.where(ServoJob.state == JobState(state))
    if reference_biopsy is not None:
        q = q.where(ServoJob.reference_biopsy_id == reference_biopsy.id)
    return list(session.scalars(q))


def update_job_state(
    session: Session,
    job: ServoJob,
    *,
    state: JobState | str,
    reason: str | None = None,
    remedy: dict[str, Any] | None = None,
    bound: dict[str, Any] | None = None,
    error: npt.ArrayLike | None = None,
    iteration: int | None = None,
    followup_biopsy: Biopsy | None = None,
    actor: str = "system",
    at: dt.datetime | None = None,
) -> ServoJob:
    """Move ``job`` to ``state`` (queued → running → converged/settled/failed/stopped/
    interrupted).

    The change is a compare-and-set on the state read from the database, so two writers (the
    loop ending a job, a request stopping it) cannot both win: the loser gets JobStateError.
    Sets ``started_at`` on running and ``ended_at`` on a terminal state (to ``at``, when it
    happened before it could be recorded, else now). Commits."""
    new = JobState(state)
    job = _fresh(session, job, new=new)
    current = job.state
    values = _changed_values(
        new,
        at=at or utcnow(),
        reason=reason,
        remedy=remedy,
        bound=bound,
        error=error,
        iteration=iteration,
        followup_biopsy=followup_biopsy,
    )
    result = session.execute(
        sa.update(ServoJob)
        .where(ServoJob.id == job.id, ServoJob.state == current)
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    assert isinstance(result, CursorResult)  # a DML statement's result (typed as any Result)
    if result.rowcount != 1:
        session.rollback()
        raise JobStateError(f"job {job.id} changed state concurrently; it is no longer {current}")
    add_audit(
        session,
        actor=actor,
        action=f"job.{new.value}",
        target=f"job/{job.id}",
        detail={"from": current.value, "reason": reason},
        rig_id=job.rig_id,
    )
    commit(session)
    session.refresh(job)
    return job


def _fresh(session: Session, job: ServoJob, *, new: JobState) -> ServoJob:
    """``job`` read again from the database, where it may become ``new`` (else
    JobStateError): the caller's object may be stale or belong to another session (the
    loop's)."""
    job_id = job.id
    fresh = session.get(ServoJob, job_id, populate_existing=True)
    if fresh is None:
        raise NotFoundError(f"no job {job_id}")
    current = fresh.state
    if new not in _NEXT_STATES.get(current, frozenset()):
        raise JobStateError(f"job {fresh.id} is {current.value}; it cannot become {new.value}")
    return fresh


def _changed_values(
    new: JobState,
    *,
    at: dt.datetime,
    reason: str | None,
    remedy: dict[str, Any] | None,
    bound: dict[str, Any] | None,
    error: npt.ArrayLike | None,
    iteration: int | None,
    followup_biopsy: Biopsy | None,
) -> dict[str, Any]:
    """``update_job_state``'s columns: the state, the fields given, and its start or end
    time (``at``)."""
    values: dict[str, Any] = {"state": new}
    if reason is not None:
        values["reason"] = reason
    if remedy is not None:
        values["remedy"] = remedy
    if bound is not None:
        values["bound"] = bound
    if error is not None:
        values["error"] = float_list(error, shape=(6,), name="error")
    if iteration is not None:
        values["iteration"] = int(iteration)
    if followup_biopsy is not None:
        values["followup_biopsy_id"] = followup_biopsy.id
    if new is JobState.RUNNING:
        values["started_at"] = at
    if new.terminal:
        values["ended_at"] = at
    return values


_TRACE_COLUMNS = ("iteration", "time_s", "T_oct_sample", "error", "v_c", "robot_q", "n_points")


def _record_dict(record: Any) -> dict[str, Any]:
    if isinstance(record, Mapping):
        return dict(record)
    if dataclasses.is_dataclass(record) and not isinstance(record, type):
        return {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}
    raise TypeError(f"a trace record is a mapping or a dataclass, not {type(record).__name__}")


def trace_values(job_id: int, record: Any) -> dict[str, Any]:
    """The trace row's column values for one iteration record (the loop's
    ``IterationRecord`` or a mapping with the same fields; ``timings_s`` or ``timings``).
    Fields beyond the trace columns go to ``extra``. Plain lists and dicts: the live event of
    an iteration is built from them, exactly as a resumed stream rebuilds it from the row."""
    d = _record_dict(record)
    missing = [k for k in _TRACE_COLUMNS if k not in d]
    if missing:
        raise ValueError(f"trace record lacks {missing}")
    timings = d.pop("timings_s", None) or d.pop("timings", None) or {}
    return {
        "job_id": job_id,
        "iteration": int(d.pop("iteration")),
        "time_s": float(d.pop("time_s")),
        "T_oct_sample": float_list(d.pop("T_oct_sample"), shape=(4, 4), name="T_oct_sample"),
        "error": float_list(d.pop("error"), shape=(6,), name="error"),
        "v_c": float_list(d.pop("v_c"), shape=(6,), name="v_c"),
        "robot_q": float_list(d.pop("robot_q"), shape=(6,), name="robot_q"),
        "n_points": int(d.pop("n_points")),
        "timings": to_jsonable(timings),
        "extra": to_jsonable(d),
    }


def append_trace(session: Session, job: ServoJob, records: Iterable[Any]) -> list[TraceRow]:
    """Store iteration records (see ``trace_values``) and advance the job's ``iteration`` and
    ``error`` to the latest. Commits."""
    try:
        return insert_trace(session, job.id, [trace_values(job.id, r) for r in records])
    except ConflictError:
        session.refresh(job)  # the rollback expired it; the caller may go on using it
        raise


def insert_trace(
    session: Session, job_id: int, values: Iterable[Mapping[str, Any]]
) -> list[TraceRow]:
    """Store trace rows given as ``trace_values`` and advance the job's ``iteration`` and
    ``error`` to the latest. ConflictError when some are stored already. Commits."""
    rows = [TraceRow(**dict(v)) for v in values]
    if not rows:
        return rows
    last = max(rows, key=lambda r: r.iteration)
    try:
        session.add_all(rows)
        session.flush()
        # A conditional UPDATE, not an attribute change: ``job`` may belong to another session.
        session.execute(
            sa.update(ServoJob)
            .where(ServoJob.id == job_id, ServoJob.iteration <= last.iteration + 1)
            .values(
                iteration=last.iteration + 1,
                error=last.error,
                rig_time_s=rig_time_of(last.extra),
                site_tre_estimate_um=site_tre_of(last.extra),
            )
            .execution_options(synchronize_session=False)
        )
        commit(session)
    except IntegrityError:
        session.rollback()
        raise ConflictError(f"job {job_id} already has some of these iterations") from None
    return rows


def rig_time_of(extra: Mapping[str, Any] | None) -> float | None:
    """A trace row's rig time (``extra.rig_time_s``), or None where it was not recorded."""
    value = (extra or {}).get("rig_time_s")
    return float(value) if isinstance(value, int | float) else None


def site_tre_of(extra: Mapping[str, Any] | None) -> float | None:
    """A trace row's estimated TRE at the job's site (``extra.site_tre_estimate_um``), or
    None."""
    value = (extra or {}).get("site_tre_estimate_um")
    return float(value) if isinstance(value, int | float) else None


def get_trace(session: Session, job: ServoJob, *, since_iteration: int = -1) -> list[TraceRow]:
    """The job's trace rows with iteration > ``since_iteration``, in order."""
    q = (
        sa.select(TraceRow)
        .where(TraceRow.job_id == job.id, TraceRow.iteration > since_iteration)
        .order_by(TraceRow.iteration)
    )
    return list(session.scalars(q))
