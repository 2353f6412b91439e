"""A servo job's records: its state in memory while the runner holds it (``job_view``,
``HeldJob``), and the writes that put its state, trace, end and follow-up biopsy in the store
(each a retryable ``Write`` for ``StoreWriter``; ``server.services.runner`` submits them)."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.rigs import Rig
from server.services.events import JobEvent
from server.servo.loop import ServoResult
from server.store import repository as repo
from server.store.errors import ConflictError, JobStateError
from server.store.jobs import insert_trace
from server.store.models import Biopsy, JobState, ServoJob, TraceRow
from server.store.writer import Write

log = logging.getLogger("octservo.api")

_JOB_COLUMNS = (
    "id",
    "rig_id",
    "reference_biopsy_id",
    "sample_id",
    "patient_id",
    "params",
    "state",
    "reason",
    "remedy",
    "bound",
    "iteration",
    "error",
    "rig_time_s",
    "site_tre_estimate_um",
    "created_at",
    "started_at",
    "ended_at",
    "followup_biopsy_id",
    "created_by",
    "rig_id",
)


def device_settings(rig: Rig, **extra: Any) -> dict[str, Any]:
    """What a biopsy records about the devices that acquired it."""
    return {
        "preset": rig.preset.name,
        "scanner": rig.scanner.name,
        "hexapod": rig.hexapod.name,
        "simulated": rig.simulated,
    } | extra


def job_view(job: ServoJob, **changes: Any) -> ServoJob:
    """A detached copy of ``job``'s columns with ``changes`` (in memory, in no session)."""
    return ServoJob(**({c: getattr(job, c) for c in _JOB_COLUMNS} | changes))


@dataclasses.dataclass
class HeldJob:
    """What the runner knows of a job it runs or whose end the store has not recorded yet."""

    view: ServoJob
    """Its state now (replaced whole, never changed in place: readers need no lock)."""
    events: list[JobEvent] = dataclasses.field(default_factory=list)
    rows: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """Its trace rows' values (``store.jobs.trace_values``)."""
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)


def running_write(job_id: int, started_at: dt.datetime) -> Write:
    """The job's ``running`` state."""

    def write(session: Session) -> None:
        job = repo.get_job(session, job_id)
        assert job is not None
        repo.update_job_state(session, job, state=JobState.RUNNING, at=started_at)

    return write


def trace_write(job_id: int, values: dict[str, Any]) -> Write:
    """One trace row (``store.jobs.trace_values``)."""

    def write(session: Session) -> None:
        # A ConflictError: an earlier attempt was written though its commit reported failure.
        with contextlib.suppress(ConflictError):
            insert_trace(session, job_id, [values])

    return write


def end_values(final: ServoJob) -> dict[str, Any]:
    """The job's end as ``server.store.pending`` keeps it in a file."""
    return {
        "state": final.state.value,
        "reason": final.reason,
        "remedy": final.remedy,
        "bound": final.bound,
        "iteration": final.iteration,
        "error": final.error,
        "ended_at": final.ended_at.isoformat() if final.ended_at else None,
    }


def end_write(
    job_id: int,
    final: ServoJob,
    *,
    rows: list[dict[str, Any]],
    started_at: dt.datetime | None,
) -> Write:
    """The job's end, in idempotent steps (a retry redoes them): what the superseded writes
    of this job did not write (the running state, the end of the trace ``rows``), then the
    end."""

    def write_end(session: Session) -> None:
        job = repo.get_job(session, job_id)
        assert job is not None
        if job.state is JobState.QUEUED and started_at is not None:
            job = repo.update_job_state(session, job, state=JobState.RUNNING, at=started_at)
        stored = session.scalar(
            sa.select(sa.func.max(TraceRow.iteration)).where(TraceRow.job_id == job_id)
        )
        missing = [v for v in rows if stored is None or v["iteration"] > stored]
        if missing and not job.state.terminal:
            insert_trace(session, job_id, missing)
        followup = (
            session.get(Biopsy, final.followup_biopsy_id) if final.followup_biopsy_id else None
        )
        try:
            repo.update_job_state(
                session,
                job,
                state=final.state,
                reason=final.reason,
                remedy=final.remedy,
                bound=final.bound,
                error=final.error,
                iteration=final.iteration,
                followup_biopsy=followup,
                at=final.ended_at,
            )
        except JobStateError:
            log.warning("job %s ended elsewhere", job_id)

    return write_end


def store_followup(
    sessions: Callable[[], Session],
    *,
    rig: Rig,
    job_id: int,
    reference_biopsy_id: int,
    actor: str,
    result: ServoResult,
    data_dir: Path,
) -> int:
    """Store a converged or settled job's follow-up C-scan as a ``follow-up`` biopsy linked
    to its reference and to the job (its ``device_settings.servo_state`` says which, with
    the job's 95 % bound where it settled); returns its id."""
    estimate = result.followup_estimate
    volume = result.followup_volume
    assert estimate is not None
    assert volume is not None
    with sessions() as session:
        reference = repo.get_biopsy(session, reference_biopsy_id)
        assert reference is not None
        sample = repo.get_sample(session, reference.sample_id)
        assert sample is not None
        biopsy = repo.create_biopsy(
            session,
            sample=sample,
            role="follow-up",
            volume=volume,
            cloud_points=estimate.points_mm,
            T_oct_sample=estimate.T_oct_sample,
            robot_q=rig.hexapod.q(),
            quality=estimate.quality,
            device_settings=device_settings(
                rig,
                method=estimate.method,
                servo_job_id=job_id,
                servo_state=result.state.value,
                **({} if result.bound is None else {"servo_bound": result.bound.to_json()}),
            ),
            acquired_by=actor,
            data_dir=data_dir,
            reference_biopsy=reference,
            rig_id=rig.rig_id,
        )
        return biopsy.id
