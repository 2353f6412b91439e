"""What a servo job's worker thread does, from its start to its recorded end: the worker half
of ``server.services.runner.JobRunner`` (which starts, stops and holds the jobs).

Each iteration record becomes its trace row's values and its SSE event in memory
(``HeldJob``), is published at once, and the row is handed to the store writer
(``StoreWriter``), which writes in order on its own connection: the loop never waits on the
database. When the store keeps refusing a write (a full disk, a read-only store) the loop is
stopped (the robot must not move unrecorded) and the job ends ``failed`` with the reason in
words. Its end is published from memory, the rig is released, and the database is retried
until it records the end (the end is also kept in a small file, so that the next start
records it if this process stops first: ``server.store.pending``). After ``converged`` the
loop's follow-up C-scan is stored as a ``follow-up`` biopsy linked to its reference and to
the job. What is held and what is written are in ``server.services.job_records``; this
module decides when.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import orm

from server.rigs import Rig
from server.services.events import Broadcaster, JobEvent, iteration_event, state_event
from server.services.job_records import (
    HeldJob,
    end_values,
    end_write,
    job_view,
    running_write,
    store_followup,
    trace_write,
)
from server.services.metrics import Metrics
from server.services.scene import LiveScene
from server.servo.loop import IterationRecord, ServoLoop, ServoResult
from server.servo.session import ObservedEstimator
from server.store.faults import safe_reason, storage_fault
from server.store.jobs import rig_time_of, site_tre_of, trace_values
from server.store.models import JobState, ServoJob, TraceRow, utcnow
from server.store.pending import forget_pending_end, save_pending_end
from server.store.space import SpaceReserve
from server.store.writer import StoreWriter, Write

log = logging.getLogger("octservo.api")

#: A trace write failing this long stops the loop (it retries with backoff meanwhile).
TRACE_FAILING_AFTER_S = 1.0
#: … as does a writer so far behind (a database locked by someone else) that the trace lags.
MAX_TRACE_LAG_S = 10.0
#: How long a job's end waits for the store to record it before it is published anyway.
END_FLUSH_S = 2.0


@dataclasses.dataclass
class ActiveJob:
    """The job the rig runs now."""

    job_id: int
    reference_biopsy_id: int
    actor: str
    """Who started it (the follow-up biopsy is acquired in their name)."""
    loop: ServoLoop
    held: HeldJob
    thread: threading.Thread | None = None
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    iterations: int = 0
    storage_failure: str | None = None
    """Why the loop was stopped because the store refused its records (the job fails)."""


class JobWorker:
    """The worker thread's steps (``_work`` its target), on the runner's rig, store writer,
    events and lock: ``JobRunner`` is one (its attributes are set in its ``__init__``)."""

    rig: Rig
    data_dir: Path
    events: Broadcaster
    metrics: Metrics
    scene: LiveScene | None
    reserve: SpaceReserve | None
    writer: StoreWriter
    _sessions: orm.sessionmaker[orm.Session]
    """For the follow-up biopsy: a connection of the runner's own."""
    _lock: threading.Lock
    """Guards ``_active`` and ``_held``."""
    _active: ActiveJob | None
    _held: dict[int, HeldJob]

    def _publish(self, active: ActiveJob, event: JobEvent, view: ServoJob | None = None) -> None:
        held = active.held
        with held.lock:  # the buffer's order is the publishing order
            if view is not None:
                held.view = view
            held.events.append(event)
            self.events.publish(active.job_id, event)

    def _storage_failed(self, active: ActiveJob, exc: BaseException) -> None:
        """The store keeps refusing the job's records: stop the robot, fail the job."""
        if active.storage_failure is None:
            active.storage_failure = safe_reason(
                "the job's record could not be stored, so the robot was stopped", exc
            )
            log.error("job %s: %s", active.job_id, active.storage_failure)
        active.loop.stop(active.storage_failure)

    def _submit(self, active: ActiveJob, write: Write, what: str) -> None:
        self.writer.submit(
            write,
            what=f"{what} of job {active.job_id}",
            failing_after_s=TRACE_FAILING_AFTER_S,
            on_failing=lambda exc: self._storage_failed(active, exc),
            group=f"job-{active.job_id}",
        )

    def _work(self, active: ActiveJob) -> None:
        job_id = active.job_id
        started_at = utcnow()

        view = job_view(active.held.view, state=JobState.RUNNING, started_at=started_at)
        self._submit(active, running_write(job_id, started_at), "the running state")
        self._publish(active, state_event(view, JobState.RUNNING, n_iterations=0), view)
        self.metrics.job_started()
        final: ServoJob
        try:
            active.loop.subscribe(lambda record: self._on_record(active, record))
            result = active.loop.run()
            final = self._finish(active, result)
        except Exception as exc:
            log.exception("servo job %s failed", job_id)
            # Something unexpected: halt the robot; it stays faulted until an operator clears it.
            self.rig.hexapod.stop()
            final = job_view(
                active.held.view,
                state=JobState.FAILED,
                reason=safe_reason("internal error", exc),
                ended_at=utcnow(),
            )
        try:
            try:
                self._record_end(active, final)
            except Exception:  # the end is published and the rig released all the same
                log.exception("job %s: handing its end to the store failed", job_id)
            # Normally the store has the end before anyone hears of it; not when it is failing.
            self.writer.flush(END_FLUSH_S)
            self._publish(active, state_event(final, final.state, n_iterations=final.iteration))
            self.metrics.job_ended(final.state.value)
        finally:
            with self._lock:
                self._active = None
            self.rig.release()
            active.done.set()

    def _on_record(self, active: ActiveJob, record: IterationRecord) -> None:
        # In memory first (the event, the state), then to the writer: never a database wait.
        values = trace_values(active.job_id, record)
        event = iteration_event(TraceRow(**values))
        active.iterations = record.iteration + 1
        view = job_view(
            active.held.view,
            iteration=active.iterations,
            error=values["error"],
            rig_time_s=rig_time_of(values["extra"]),
            site_tre_estimate_um=site_tre_of(values["extra"]),
        )
        with active.held.lock:
            active.held.rows.append(values)
        self._publish(active, event, view)
        self._submit(active, trace_write(active.job_id, values), f"iteration {record.iteration}")
        lag_s = self.writer.oldest_age_s()
        if lag_s > MAX_TRACE_LAG_S:
            self._storage_failed(active, TimeoutError(f"the store lags {lag_s:.0f} s behind"))
        try:
            self.metrics.observe_iteration(record)
            if self.scene is not None:
                estimator = active.loop.reference.estimator
                last = estimator.last if isinstance(estimator, ObservedEstimator) else None
                points = last.points_mm if last is not None else np.zeros((0, 3))
                T_oct_platform = self.rig.T_oct_base_estimate @ self.rig.hexapod.T_base_platform()
                self.scene.show_live(points, record.T_oct_sample, T_oct_platform=T_oct_platform)
        except Exception:  # a viewer or a metric must never stop a repositioning
            log.warning(
                "job %s: updating metrics or the scene failed", active.job_id, exc_info=True
            )

    def _finish(self, active: ActiveJob, result: ServoResult) -> ServoJob:
        """The job's end, in memory (the follow-up biopsy stored first when it converged)."""
        state, reason = JobState(result.state), result.reason
        if active.storage_failure is not None:
            state, reason = JobState.FAILED, active.storage_failure
        followup_id: int | None = None
        if state.reached and result.followup_volume is not None:  # settled too, marked so
            try:
                followup_id = store_followup(
                    self._sessions,
                    rig=self.rig,
                    job_id=active.job_id,
                    reference_biopsy_id=active.reference_biopsy_id,
                    actor=active.actor,
                    result=result,
                    data_dir=self.data_dir,
                )
            except Exception as exc:
                log.exception("job %s: storing the follow-up biopsy failed", active.job_id)
                reason = safe_reason(
                    f"{state.value}, but the follow-up biopsy could not be stored", exc
                )
                state = JobState.FAILED
        error = active.held.view.error
        if result.final_error is not None:
            error = [float(v) for v in result.final_error]
        return job_view(
            active.held.view,
            state=state,
            reason=reason,
            remedy=_remedy(result) if state is JobState(result.state) else None,
            error=error,
            bound=None if result.bound is None else result.bound.to_json(),
            iteration=result.iterations,
            followup_biopsy_id=followup_id,
            ended_at=utcnow(),
        )

    def _record_end(self, active: ActiveJob, final: ServoJob) -> None:
        """Hand the end to the writer (retried until written, critical: it may use the disk
        reserve); keep it in a file while it is not written; forget the job once it is."""
        job_id, data_dir = active.job_id, self.data_dir
        end = end_values(final)
        with active.held.lock:
            rows = list(active.held.rows)
        write_end = end_write(job_id, final, rows=rows, started_at=active.held.view.started_at)

        def keep_in_a_file(exc: BaseException) -> None:
            log.error("job %s: its end is not recorded yet (%s); retrying", job_id, exc)
            try:
                if self.reserve is not None:
                    self.reserve.critical(lambda: save_pending_end(data_dir, job_id, end))
                else:
                    save_pending_end(data_dir, job_id, end)
            except OSError as file_exc:
                fault = storage_fault(file_exc)
                log.error("job %s: its end cannot be kept either (%s)", job_id, fault or file_exc)

        def written() -> None:
            forget_pending_end(data_dir, job_id)
            with self._lock:
                self._held.pop(job_id, None)

        with active.held.lock:
            active.held.view = final
        # One write for the rest: a running state or trace row still retried (a full disk)
        # must not hold the end back, and the end may use the reserve.
        self.writer.supersede(f"job-{job_id}")
        self.writer.submit(
            write_end,
            what=f"the end of job {job_id}",
            critical=True,
            on_failing=keep_in_a_file,
            on_written=written,
        )


def _remedy(result: ServoResult) -> dict[str, Any] | None:
    """A failed run's remedy a person can follow, as the job stores it (``Job.remedy``): the
    sample put back by hand or the robot homed (``Replacement``), or the cover that blanks
    the sample tilted (``CoverTilt``)."""
    remedy = result.replacement or result.cover_tilt
    return None if remedy is None else remedy.to_json()
