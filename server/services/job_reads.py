"""A servo job as a reader sees it: its state, trace, events and settings, from the runner's
memory while it holds the job (running, or ended and not yet recorded: newer than the store),
else from the store (which then has all of it). Decided here, once, for every read.

Reads the runner answers from memory need no worker thread (``view_async`` answers on the
event loop); those the store answers block, and run in a worker thread when awaited.
"""

from __future__ import annotations

import functools
from collections.abc import AsyncGenerator, Callable
from typing import TypeVar

import anyio.to_thread
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.services.errors import NotFound
from server.services.events import Broadcaster, JobEvent, read_stored_events
from server.services.lookups import load_job
from server.services.runner import JobRunner
from server.store import repository as repo
from server.store.db import Database
from server.store.models import JobState, ServoJob, TraceRow

T = TypeVar("T")


async def in_worker(fn: Callable[..., T], /, *args: object, **kw: object) -> T:
    """``fn(*args, **kw)`` in a worker thread of the request pool (as the routes' own)."""
    return await anyio.to_thread.run_sync(functools.partial(fn, *args, **kw))


class JobReads:
    """A job's reads: the runner's memory while it holds the job, else the store."""

    def __init__(self, *, runner: JobRunner, db: Database, events: Broadcaster) -> None:
        self.runner = runner
        self.db = db
        self.events = events

    def held_view(self, job_id: int) -> ServoJob | None:
        """The job's state in the runner's memory, or None when the store has all of it
        (no I/O)."""
        held = self.runner.held(job_id)
        return None if held is None else held.view

    def view(self, job_id: int) -> ServoJob:
        """The job's state (blocking: the store when the runner does not hold it)."""
        held = self.held_view(job_id)
        if held is not None:
            return held
        with self.db.session() as session:
            return load_job(session, job_id)

    async def view_async(self, job_id: int) -> ServoJob:
        """``view`` without a worker thread while the runner holds the job, else in one."""
        held = self.held_view(job_id)
        if held is not None:
            return held
        return await in_worker(self.view, job_id)

    def require(self, job_id: int) -> int:
        """The job's id once it is known to exist (NotFound otherwise); its own short
        session (a stream may last minutes and must not hold a transaction)."""
        if self.held_view(job_id) is not None:
            return job_id
        with self.db.session() as session:
            return load_job(session, job_id).id

    def page(
        self, session: Session, *, state: JobState | None, offset: int, limit: int
    ) -> tuple[list[ServoJob], int]:
        """One page of jobs, newest first (those the runner holds as it has them), and how
        many there are in all."""
        items = repo.list_jobs(session, state=state, offset=offset, limit=limit)
        held = self.runner.held_views()  # newer than the store while they run or end unrecorded
        q = sa.select(sa.func.count()).select_from(ServoJob)
        if state is not None:
            q = q.where(ServoJob.state == state)
        return [held.get(j.id, j) for j in items], int(session.scalar(q) or 0)

    def trace(self, job_id: int) -> tuple[ServoJob, list[TraceRow]]:
        """The job and its trace rows, in order (blocking)."""
        held_rows = self.runner.trace(job_id)
        if held_rows is not None:
            return self.view(job_id), held_rows
        with self.db.session() as session:
            job = load_job(session, job_id)
            return job, repo.get_trace(session, job)

    async def follow(self, job_id: int, *, after: int = 0) -> AsyncGenerator[JobEvent, None]:
        """The job's events with id > ``after``: those already published, then the live
        ones, until its terminal state (or a client that fell too far behind: it resumes by
        id). NotFound (before any event) when there is no such job. Close it (``aclosing``)
        when the stream ends early: its subscription is given back then."""
        sub = self.events.subscribe(job_id)  # before reading the store: nothing falls between
        try:
            # The runner's buffer while it holds the job, else the store (which then has all).
            found = self.runner.events_after(job_id, after)
            from_store = found is None
            if found is None:
                try:
                    found = await in_worker(read_stored_events, self.db, job_id, after=after)
                except LookupError:
                    raise NotFound.of("job", job_id) from None
            job, stored = found
            sent = after
            for ev in stored:
                yield ev
                sent = ev.id
                if ev.terminal:
                    return
            # The store's events end with the terminal one (it was sent above, or lies before
            # ``after``). The runner's view turns terminal a moment before it publishes that
            # event (the end waits for the store first): then it is still to come, below.
            if job.state.terminal and (from_store or self.runner.ended_published(job_id)):
                return
            while True:
                ev = await sub.queue.get()
                if ev.id <= sent:
                    continue
                yield ev
                sent = ev.id
                if ev.terminal or sub.overflowed:
                    return
        finally:
            self.events.unsubscribe(job_id, sub)
