"""The cyclic collector's full collections, moved off the floods (issue 27): what ``serve``'s
process runs beside the stop door (``server/api/door_server.py``).

Why: a flood's connections live long enough to be promoted to the oldest generation
(~40 objects each), and CPython starts a full collection when that generation has grown by a
quarter since the last one: a burst of 1000 connections set one off, in the burst, every
thread stopped for it (the door's, the halt's), 75-365 ms on the loaded 2-core machine
(measured: 55 000-100 000 objects walked, those made after startup's ``gc.freeze``: numba's
and pydantic's lazily built tables, the flood's own connections). The young generations'
collections (a few ms) stay automatic; the full ones come from a thread of their own, every
``EVERY_S``, when the port is quiet (at most ``QUIET_PER_S`` new connections in the last
second), and at the latest after ``LATEST_S``: a stop may still meet one, but not because a
flood came with it. The first one instead freezes what came since startup (the tables built
lazily: the kernels' warm-up, the routes' first calls), once, without walking it: walked, it
took 0.4-1.9 s under load, a press waiting (measured); the cyclic garbage among it then
stays, once.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable

__all__ = ["EVERY_S", "LATEST_S", "QUIET_PER_S", "QuietCollector"]

log = logging.getLogger("octservo.api")

#: How often a full collection is due (often: each walks what came since the last), and how
#: long a busy port may put it off.
EVERY_S = 10.0
LATEST_S = 300.0
#: New connections in the last second below which the port counts as quiet.
QUIET_PER_S = 20
#: The oldest generation's threshold that never comes (the young ones' stay as they were).
NEVER = 1 << 30


class QuietCollector:
    """Full collections on a thread of its own, when ``accepted()`` (the connections accepted
    so far) says the port is quiet (at most ``quiet_per_s`` new ones per ``tick_s``; see the
    module docstring); ``close`` gives the collector its own thresholds back."""

    def __init__(
        self,
        *,
        accepted: Callable[[], int],
        every_s: float = EVERY_S,
        latest_s: float = LATEST_S,
        quiet_per_s: int = QUIET_PER_S,
        tick_s: float = 1.0,
    ) -> None:
        self.accepted = accepted
        self.every_s = every_s
        self.latest_s = latest_s
        self.quiet_per_s = quiet_per_s
        self.tick_s = tick_s
        self.collections = 0
        self._thresholds = gc.get_threshold()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="octservo-full-gc", daemon=True)

    def start(self) -> None:
        young, middle, _ = self._thresholds
        gc.set_threshold(young, middle, NEVER)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        gc.set_threshold(*self._thresholds)

    def _run(self) -> None:
        last_s = time.monotonic()
        seen = self.accepted()
        while not self._stop.wait(self.tick_s):
            now_s, count = time.monotonic(), self.accepted()
            came, seen = count - seen, count
            waited_s = now_s - last_s
            if waited_s >= self.latest_s or (waited_s >= self.every_s and came <= self.quiet_per_s):
                t0 = time.perf_counter()
                found = 0
                if self.collections:
                    found = gc.collect()
                else:  # the first time: what came since startup frozen, not walked (above)
                    gc.freeze()
                self.collections += 1
                log.debug(
                    "a full collection: %d found, %.0f ms", found, (time.perf_counter() - t0) * 1e3
                )
                last_s = time.monotonic()
