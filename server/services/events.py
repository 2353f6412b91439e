"""Server-Sent Events of servo jobs: one ``iteration`` event per loop iteration, one
``state`` event per state change, numbered so that a client can resume.

Event ids are a function of the job's state and trace, so a resumed stream
(``Last-Event-ID``) is rebuilt exactly as it was sent live:

    1           state queued
    2           state running             (once the job started)
    3 + i       iteration i               (i = 0, 1, …)
    3 + n       the terminal state        (n = iterations done)

The job runner keeps every event of the job it holds (running, or ended and not yet recorded)
in memory and publishes it at once; the store writer records the rows behind it. A stream
subscribes before it reads the runner's buffer, or the store once the runner has let the job
go (the store then holds all of it), so it misses nothing and drops the duplicates by id.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
from collections import defaultdict
from typing import Any, Literal

import pydantic_core

from server.store.models import JobState, ServoJob, TraceRow
from server.store.repository import get_trace

log = logging.getLogger("octservo.api")

QUEUED_ID = 1
RUNNING_ID = 2
FIRST_ITERATION_ID = 3
#: Events a slow client may lag behind before its stream is cut (it resumes by id).
MAX_BACKLOG = 10_000

EventType = Literal["iteration", "state"]


@dataclasses.dataclass(frozen=True)
class JobEvent:
    """One SSE event of a job."""

    id: int
    """Monotonically increasing per job (see the module docstring)."""
    event: EventType
    data: dict[str, Any]

    @property
    def terminal(self) -> bool:
        return self.event == "state" and JobState(self.data["state"]).terminal

    @functools.cached_property
    def wire_data(self) -> str:
        """The event's data as JSON, serialised once for every stream that sends it (FastAPI
        would encode ``data`` again for each client: 20 clients, 20 encodings). Not finite
        numbers are sent as null, as FastAPI sends them."""
        return pydantic_core.to_json(self.data, inf_nan_mode="null").decode()

    @functools.cached_property
    def wire_frame(self) -> bytes:
        """The whole SSE frame, built once for every stream: the bytes FastAPI's
        ``format_sse_event`` makes of it (``wire_data`` is one line: JSON escapes newlines)."""
        return f"event: {self.event}\ndata: {self.wire_data}\nid: {self.id}\n\n".encode()


def iteration_event(row: TraceRow) -> JobEvent:
    return JobEvent(
        id=FIRST_ITERATION_ID + row.iteration,
        event="iteration",
        data={
            "job_id": row.job_id,
            "iteration": row.iteration,
            "time_s": row.time_s,
            "rig_time_s": row.extra.get("rig_time_s"),
            "error": row.error,
            "T_oct_sample": row.T_oct_sample,
            "v_c": row.v_c,
            "robot_q": row.robot_q,
            "n_points": row.n_points,
            "n_pca_points": row.extra.get("n_pca_points"),
            "timings_s": row.timings,
            "step_scale": row.extra.get("step_scale"),
        },
    )


def state_event(job: ServoJob, state: JobState, *, n_iterations: int) -> JobEvent:
    """The event of ``job`` entering ``state`` (the terminal one carries the outcome)."""
    if state is JobState.QUEUED:
        eid = QUEUED_ID
    elif state is JobState.RUNNING:
        eid = RUNNING_ID
    else:
        eid = FIRST_ITERATION_ID + n_iterations
    final = state.terminal
    return JobEvent(
        id=eid,
        event="state",
        data={
            "job_id": job.id,
            "state": state.value,
            "reason": job.reason if final else None,
            "iteration": n_iterations if final else 0,
            "error": job.error if final else None,
            "bound": job.bound if final else None,
            "biopsy_id": job.reference_biopsy_id,
            "followup_biopsy_id": job.followup_biopsy_id if final else None,
        },
    )


def stored_events(job: ServoJob, rows: list[TraceRow], *, after: int = 0) -> list[JobEvent]:
    """The events the store implies for ``job`` with id > ``after``; ``rows`` are its trace
    rows (all of them, or at least those with iteration > after - 3)."""
    events = [state_event(job, JobState.QUEUED, n_iterations=0)]
    if job.started_at is not None:
        events.append(state_event(job, JobState.RUNNING, n_iterations=0))
    events += [iteration_event(r) for r in rows]
    if job.state.terminal:
        n = max(job.iteration, rows[-1].iteration + 1 if rows else 0)
        events.append(state_event(job, job.state, n_iterations=n))
    return [e for e in events if e.id > after]


def read_stored_events(db: Any, job_id: int, *, after: int) -> tuple[ServoJob, list[JobEvent]]:
    """The job (fresh from the database) and its stored events after ``after``."""
    with db.session() as session:
        job = session.get(ServoJob, job_id, populate_existing=True)
        if job is None:
            raise LookupError(job_id)
        rows = get_trace(session, job, since_iteration=after - FIRST_ITERATION_ID)
        return job, stored_events(job, rows, after=after)


class Subscription:
    """A client's queue of a job's live events."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[JobEvent] = asyncio.Queue(maxsize=MAX_BACKLOG)
        self.overflowed = False


class Broadcaster:
    """Fan-out of job events from the runner's thread to the SSE streams on the event loop.

    ``publish`` may be called from any thread (``call_soon_threadsafe``)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._subscribers: dict[int, set[Subscription]] = defaultdict(set)

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        """The event loop the streams run on (where ``publish`` delivers)."""
        return self._loop

    def subscribe(self, job_id: int) -> Subscription:
        sub = Subscription()
        self._subscribers[job_id].add(sub)
        return sub

    def unsubscribe(self, job_id: int, sub: Subscription) -> None:
        subs = self._subscribers.get(job_id)
        if subs is not None:
            subs.discard(sub)
            if not subs:
                del self._subscribers[job_id]

    def subscriber_count(self, job_id: int) -> int:
        return len(self._subscribers.get(job_id, ()))

    def publish(self, job_id: int, event: JobEvent) -> None:
        try:
            self._loop.call_soon_threadsafe(self._deliver, job_id, event)
        except RuntimeError:  # the loop has closed: the server is gone, nobody listens
            log.debug("event %s of job %s dropped: the event loop is closed", event.id, job_id)

    def _deliver(self, job_id: int, event: JobEvent) -> None:
        for sub in list(self._subscribers.get(job_id, ())):
            try:
                sub.queue.put_nowait(event)
            except asyncio.QueueFull:
                # The client cannot keep up: end its stream; it resumes from the store by id.
                sub.overflowed = True
