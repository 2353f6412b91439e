"""The background job runner: one servo loop at a time per rig, in a worker thread.

The event loop stays free for requests and event streams, and the servo loop never waits on
the database (``server.services.job_worker``: what the worker thread does). While a job is
held here (running, or ended and not yet recorded) its state, trace and events are served
from memory; once its end is in the database the store serves them. The stops run on a lane
of their own (``STOP_LANE``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import logging
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from server.devices.interfaces import HaltReport
from server.rigs import Rig
from server.services.events import Broadcaster, JobEvent, state_event
from server.services.job_records import HeldJob, job_view
from server.services.job_worker import ActiveJob, JobWorker
from server.services.metrics import Metrics
from server.services.scene import LiveScene
from server.servo.loop import Reference, ServoLoop
from server.servo.params import ResolvedParams
from server.store.db import Database
from server.store.models import JobState, ServoJob, TraceRow
from server.store.space import SpaceReserve
from server.store.writer import StoreWriter

log = logging.getLogger("octservo.api")
T = TypeVar("T")

#: The stops' own threads: an emergency or job stop waits for the controller's answer here,
#: never behind the request thread pool (which a flood of slow requests can fill) and never on
#: the event loop (a real controller's round trip, a reconnect on a lost link).
STOP_LANE = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="octservo-stop")


#: Event loops that serve stops only (the stop door's, ``server.api.stop_door``): a stop
#: there runs on that loop's own thread, not handed to ``STOP_LANE`` and back (under a
#: flood each hand-off waits for the GIL); nothing but other stops waits behind it.
_STOP_LOOPS: weakref.WeakSet[asyncio.AbstractEventLoop] = weakref.WeakSet()


def serves_stops_only(loop: asyncio.AbstractEventLoop) -> None:
    """``loop`` runs the stop lane itself (see ``_STOP_LOOPS``)."""
    _STOP_LOOPS.add(loop)


async def on_stop_lane(fn: Callable[..., T], /, *args: Any, **kw: Any) -> T:
    """``fn(*args, **kw)`` on the stop lane, awaited (on a loop that serves stops only, run
    there)."""
    loop = asyncio.get_running_loop()
    if loop in _STOP_LOOPS:
        return fn(*args, **kw)
    return await loop.run_in_executor(STOP_LANE, functools.partial(fn, *args, **kw))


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


class JobRunner(JobWorker):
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
