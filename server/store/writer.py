"""A writer thread for the callers that must not wait on the database.

The servo loop (each iteration's trace row), the emergency stop (its audit) and a job's end
(its final state) hand their writes to ``StoreWriter.submit`` and go on at once. The writer
runs them in order, one transaction each, on its own connection (not the request pool), and
retries a write that fails (a full disk, a read-only store, a locked database) until it
succeeds, it gives up (``give_up_after_s``) or the writer closes. ``on_failing`` tells the
caller once that a write keeps failing (the runner then stops the robot: it must not move
unrecorded). A ``critical`` write may use the disk reserve (``SpaceReserve``).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from server.store.faults import storage_fault
from server.store.space import SpaceReserve

log = logging.getLogger("octservo.store")

Write = Callable[[Session], None]
#: Backoff between retries of a failing write: doubles from the first to the last.
RETRY_FIRST_S = 0.05
RETRY_MAX_S = 2.0


@dataclasses.dataclass
class _Task:
    write: Write
    what: str
    critical: bool
    failing_after_s: float
    give_up_after_s: float | None
    on_failing: Callable[[BaseException], None] | None
    on_written: Callable[[], None] | None
    group: str | None = None
    submitted_at: float = dataclasses.field(default_factory=time.monotonic)
    cancelled: bool = False


class StoreWriter:
    """Runs submitted writes in order in one thread; ``submit`` never blocks."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        reserve: SpaceReserve | None = None,
        name: str = "octservo-store-writer",
    ) -> None:
        self._sessions = sessions
        self._reserve = reserve
        self._tasks: collections.deque[_Task] = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._deadline: float | None = None
        self._busy = False
        self.failures = 0
        """Failed attempts so far (the metrics and the tests read it)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(
        self,
        write: Write,
        *,
        what: str,
        critical: bool = False,
        failing_after_s: float = 0.0,
        give_up_after_s: float | None = None,
        on_failing: Callable[[BaseException], None] | None = None,
        on_written: Callable[[], None] | None = None,
        group: str | None = None,
    ) -> None:
        """Queue ``write(session)`` (it commits, and must be retryable). ``on_failing(exc)`` is
        called once when it has kept failing for ``failing_after_s``; ``on_written`` once it
        succeeded. Both run in the writer's thread and must be quick. ``group``: see
        ``supersede``."""
        task = _Task(
            write, what, critical, failing_after_s, give_up_after_s, on_failing, on_written, group
        )
        with self._cond:
            if self._closing:
                log.error("the store writer is closed: %s is not written", what)
                return
            self._tasks.append(task)
            self._cond.notify_all()

    def supersede(self, group: str) -> int:
        """Drop the writes of ``group`` not done yet (the one being retried stops at its next
        attempt): a later write does their work (a job's end writes what its trace lacks).
        Returns how many."""
        with self._cond:
            found = [t for t in self._tasks if t.group == group and not t.cancelled]
            for task in found:
                task.cancelled = True
            self._cond.notify_all()
            return len(found)

    def backlog(self) -> int:
        """Writes queued or in progress."""
        with self._cond:
            return len(self._tasks) + int(self._busy)

    def oldest_age_s(self) -> float:
        """How long the oldest queued write has waited (0 when none)."""
        with self._cond:
            return time.monotonic() - self._tasks[0].submitted_at if self._tasks else 0.0

    def flush(self, timeout_s: float) -> bool:
        """Wait until everything submitted so far is written (True) or the timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._tasks or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, *, timeout_s: float) -> None:
        """Write what is queued (retrying for at most ``timeout_s``), then end the thread."""
        with self._cond:
            self._closing = True
            self._deadline = time.monotonic() + timeout_s
            self._cond.notify_all()
        self._thread.join(timeout_s + 1.0)
        with self._cond:
            left = [t.what for t in self._tasks]
        if left:
            log.error("the store writer closed with %d writes not done: %s", len(left), left)

    # -- the thread -------------------------------------------------------------------------
    def _next(self) -> _Task | None:
        with self._cond:
            while not self._tasks:
                if self._closing:
                    return None
                self._cond.wait()
            if self._past_deadline():
                return None  # closing and out of time: what is left stays listed, not done
            self._busy = True
            return self._tasks[0]

    def _past_deadline(self) -> bool:
        """Closing, and its time to write is up (call with ``_cond`` held)."""
        return self._deadline is not None and time.monotonic() >= self._deadline

    def _done(self) -> None:
        with self._cond:
            self._tasks.popleft()
            self._busy = False
            self._cond.notify_all()

    def _attempt(self, task: _Task) -> None:
        def once() -> None:
            with self._sessions() as session:
                task.write(session)

        if task.critical and self._reserve is not None:
            self._reserve.critical(once)
        else:
            once()

    def _run(self) -> None:
        while (task := self._next()) is not None:
            if not self._process(task):
                with self._cond:  # closed before it was written: it stays listed
                    self._busy = False
                    self._cond.notify_all()
                return
            self._done()

    def _process(self, task: _Task) -> bool:
        """Write ``task``, retrying; False when the writer closed before it could (past
        ``close``'s time: no attempt after it, so a write never lands after its process
        let go of the store: a test's or the next start's view of it is the last word)."""
        first_failure: float | None = None
        warned = False
        delay_s = RETRY_FIRST_S
        while True:
            if task.cancelled:
                return True
            try:
                self._attempt(task)
            except Exception as exc:
                self.failures += 1
                now = time.monotonic()
                if first_failure is None:
                    first_failure = now
                    fault = storage_fault(exc)
                    log.warning(
                        "writing %s failed (%s); retrying",
                        task.what,
                        fault.summary if fault else repr(exc),
                        exc_info=fault is None,
                    )
                if not warned and task.on_failing and now - first_failure >= task.failing_after_s:
                    warned = True
                    try:
                        task.on_failing(exc)
                    except Exception:
                        log.exception("the failure callback of %s failed", task.what)
                if task.give_up_after_s is not None and now - first_failure >= task.give_up_after_s:
                    log.error("gave up writing %s: %r", task.what, exc)
                    return True
                with self._cond:
                    if self._deadline is not None:  # closing: wait no longer than its time
                        delay_s = min(delay_s, max(self._deadline - now, 0.0))
                    self._cond.wait(delay_s)  # a close() wakes it early
                    if self._past_deadline():
                        log.error("gave up writing %s: the store writer closed", task.what)
                        return False
                delay_s = min(2 * delay_s, RETRY_MAX_S)
                continue
            if first_failure is not None:
                waited_s = time.monotonic() - first_failure
                log.warning("wrote %s after %.1f s of failures", task.what, waited_s)
            if task.on_written is not None:
                try:
                    task.on_written()
                except Exception:
                    log.exception("the callback of %s failed", task.what)
            return True
