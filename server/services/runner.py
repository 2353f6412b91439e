"""The background job runner: one servo loop at a time per rig, in a worker thread.

The event loop stays free for requests and event streams, and the servo loop never waits on
the database: each iteration record becomes its trace row's values and its SSE event in
memory (``HeldJob``), is published at once, and the row is handed to the store writer
(``StoreWriter``), which writes in order on its own connection. While a job is held here
(running, or ended and not yet recorded) its state, trace and events are served from memory;
once its end is in the database the store serves them.

When the store keeps refusing a write (a full disk, a read-only store) the loop is stopped
(the robot must not move unrecorded) and the job ends ``failed`` with the reason in words.
Its end is published from memory, the rig is released, and the database is retried until it
records the end (the end is also kept in a small file, so that the next start records it if
this process stops first: ``server.store.pending``). After ``converged`` the loop's follow-up
C-scan is stored as a ``follow-up`` biopsy linked to its reference and to the job. What is
held and what is written are in ``server.services.job_records``; this module decides when.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from server.devices.interfaces import HaltReport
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
from server.services.meshes import Rig
from server.services.metrics import Metrics
from server.services.scene import LiveScene
from server.servo.loop import IterationRecord, Reference, ServoLoop, ServoResult
from server.servo.params import ResolvedParams
from server.servo.session import ObservedEstimator
from server.store.db import Database
from server.store.faults import safe_reason, storage_fault
from server.store.jobs import trace_values
from server.store.models import JobState, ServoJob, TraceRow, utcnow
from server.store.pending import forget_pending_end, save_pending_end
from server.store.space import SpaceReserve
from server.store.writer import StoreWriter, Write

log = logging.getLogger("octservo.api")

#: The stops' own threads: an emergency or job stop waits for the controller's answer here,
#: never behind the request thread pool (which a flood of slow requests can fill) and never on
#: the event loop (a real controller's round trip, a reconnect on a lost link).
STOP_LANE = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="octservo-stop")


async def on_stop_lane(fn: Callable[..., T], /, *args: Any, **kw: Any) -> T:
    """``fn(*args, **kw)`` on the stop lane, awaited."""
    return await asyncio.get_running_loop().run_in_executor(
        STOP_LANE, functools.partial(fn, *args, **kw)
    )


T = TypeVar("T")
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


class StartCancelled(RuntimeError):
    """An emergency stop came between a job's request and its start: it does not run."""


@dataclasses.dataclass(frozen=True)
class EmergencyStop:
    """What an emergency stop did: the controller's word on the halt, and the job it ended."""

    halt: HaltReport
    """Whether the controller confirmed that nothing moves (the answer is 2xx only then)."""
    stopped_job_id: int | None = None
    """The job it ended (it was running when the stop reached its loop)."""
    ended_job_id: int | None = None
    """A job whose own end came first (converged, failed or stopped just before)."""
    ended_state: str | None = None
    """How that job had ended."""


class JobRunner:
    """Starts, stops and finishes servo jobs on one rig."""

    def __init__(
        self,
        *,
        db: Database,
        rig: Rig,
        data_dir: Path,
        events: Broadcaster,
        metrics: Metrics,
        scene: LiveScene | None = None,
        writer: StoreWriter | None = None,
        reserve: SpaceReserve | None = None,
    ) -> None:
        self.db = db
        self.rig = rig
        self.data_dir = Path(data_dir)
        self.events = events
        self.metrics = metrics
        self.scene = scene
        self.reserve = reserve
        self._own_writer = writer is None
        self.writer = writer or StoreWriter(db.private_sessionmaker(), reserve=reserve)
        self._sessions = db.private_sessionmaker()
        """For the follow-up biopsy: a connection of the runner's own."""
        self._lock = threading.Lock()
        self._active: ActiveJob | None = None
        self._held: dict[int, HeldJob] = {}
        self._estops = 0
        """Emergency stops so far: a job whose request began before the latest one does not
        start (``start``'s ``estops_seen``)."""

    @property
    def estops(self) -> int:
        """How many emergency stops this runner has seen (read it when a job's request
        begins, and give it to ``start``)."""
        with self._lock:
            return self._estops

    @property
    def active(self) -> ActiveJob | None:
        with self._lock:
            return self._active

    def held(self, job_id: int) -> HeldJob | None:
        """The job's state in memory while it runs or its end is not recorded yet, else None
        (then the store has all of it)."""
        with self._lock:
            return self._held.get(job_id)

    def held_views(self) -> dict[int, ServoJob]:
        with self._lock:
            return {job_id: h.view for job_id, h in self._held.items()}

    def events_after(self, job_id: int, after: int) -> tuple[ServoJob, list[JobEvent]] | None:
        """A held job's state and its events with id > ``after``; None when not held. The
        state turns terminal a moment before the terminal event is published (its end waits
        for the store first): ``ended_published`` tells."""
        held = self.held(job_id)
        if held is None:
            return None
        with held.lock:
            return held.view, [e for e in held.events if e.id > after]

    def ended_published(self, job_id: int) -> bool:
        """Whether a held job's terminal event is published (False when not held)."""
        held = self.held(job_id)
        if held is None:
            return False
        with held.lock:
            return bool(held.events) and held.events[-1].terminal

    def trace(self, job_id: int) -> list[TraceRow] | None:
        """A held job's trace rows (detached), else None."""
        held = self.held(job_id)
        if held is None:
            return None
        with held.lock:
            return [TraceRow(**v) for v in held.rows]

    def start(
        self,
        *,
        job: ServoJob,
        reference: Reference,
        reference_points_mm: np.ndarray,
        params: ResolvedParams,
        actor: str,
        estops_seen: int | None = None,
    ) -> ActiveJob:
        """Run ``job`` (queued, in the store) in a worker thread, with ``params`` resolved
        against this rig's envelope. The caller has claimed the rig (``Rig.try_claim``); the
        worker releases it when the job ends. ``estops_seen``:
        ``estops`` when the job's request began; StartCancelled when an emergency stop came
        since (checked under the lock the stop takes, so either the stop sees this job and
        ends it, or the job sees the stop and does not start)."""
        loop = ServoLoop(
            scanner=self.rig.scanner,
            hexapod=self.rig.hexapod,
            T_oct_base_estimate=self.rig.T_oct_base_estimate,
            reference=reference,
            params=params,
            safety=self.rig.safety,
        )
        view = job_view(job)
        held = HeldJob(view=view, events=[state_event(view, JobState.QUEUED, n_iterations=0)])
        active = ActiveJob(
            job_id=job.id,
            reference_biopsy_id=job.reference_biopsy_id,
            actor=actor,
            loop=loop,
            held=held,
        )
        with self._lock:
            if self._active is not None:
                raise RuntimeError(f"job {self._active.job_id} is still active")
            if estops_seen is not None and estops_seen != self._estops:
                raise StartCancelled(
                    f"an emergency stop came while job {job.id} was starting: it did not run"
                )
            self._active = active
            self._held[job.id] = held
        self.rig.relabel(f"servo job {job.id}")
        try:
            if self.scene is not None:
                self.scene.show_reference(reference_points_mm, reference.T_oct_sample)
            active.thread = threading.Thread(
                target=self._work, args=(active,), name=f"servo-job-{job.id}", daemon=True
            )
            active.thread.start()
        except BaseException:
            with self._lock:
                self._active = None
                self._held.pop(job.id, None)
            raise
        return active

    def stop(self, job_id: int, *, reason: str, emergency: bool = False) -> bool:
        """Ask the running job ``job_id`` to stop (within one control step): it begins no
        scan and no move from here. False when it is not the one running, or had already
        ended. Thread-safe; it halts the hexapod (a controller round trip on a real one), so
        the routes call it off the event loop."""
        active = self.active
        if active is None or active.job_id != job_id:
            return False
        return active.loop.stop(reason, emergency=emergency)

    def emergency_stop(self, *, reason: str) -> EmergencyStop:
        """Halt the robot now and end any running or starting job; the hexapod stays faulted
        until cleared. Says whether the controller confirmed the halt, and which job it ended
        or which one had ended by itself just before (its loop's end came first; the job is
        still being recorded). Thread-safe; blocks for the controller's answer (off the event
        loop)."""
        with self._lock:
            self._estops += 1  # a job still starting sees it and does not run
            active = self._active
        stopped = ended = None
        if active is not None:
            # The loop's flag first (no scan or move begins after it), then the halt, once.
            if active.loop.stop(reason, emergency=True, halt=False):
                stopped = active.job_id
            else:
                ended = active.job_id
        halt = self.rig.hexapod.stop()
        if ended is not None and active is not None:
            return EmergencyStop(halt=halt, ended_job_id=ended, ended_state=active.loop.state)
        return EmergencyStop(halt=halt, stopped_job_id=stopped)

    def wait(self, job_id: int, timeout_s: float) -> bool:
        """Block until job ``job_id`` is no longer running here (True) or the timeout."""
        active = self.active
        if active is None or active.job_id != job_id:
            return True
        return active.done.wait(timeout_s)

    async def wait_async(self, job_id: int, timeout_s: float) -> bool:
        """``wait`` on the event loop, without a worker thread."""
        active = self.active
        if active is None or active.job_id != job_id:
            return True
        deadline = time.monotonic() + timeout_s
        while not active.done.is_set():
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    def shutdown(self, *, timeout_s: float) -> None:
        """Stop the running job cleanly (state ``stopped``), wait for its thread, then let the
        writer record what it holds."""
        active = self.active
        if active is not None:
            active.loop.stop("the server shut down")
            if not active.done.wait(timeout_s):
                log.error("servo job %s did not stop within %.0f s", active.job_id, timeout_s)
        if self._own_writer:
            self.writer.close(timeout_s=timeout_s)

    # -- the worker -------------------------------------------------------------------------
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
        view = job_view(active.held.view, iteration=active.iterations, error=values["error"])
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
        if state is JobState.CONVERGED and result.followup_volume is not None:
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
                state = JobState.FAILED
                reason = safe_reason("converged, but the follow-up biopsy could not be stored", exc)
        error = active.held.view.error
        if result.final_error is not None:
            error = [float(v) for v in result.final_error]
        return job_view(
            active.held.view,
            state=state,
            reason=reason,
            error=error,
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
