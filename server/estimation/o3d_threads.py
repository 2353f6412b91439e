"""Open3D's registrations on one thread: the same clouds give the same pose.

Open3D (0.18 and later) runs a registration's sums on oneAPI TBB, whose parallel reduction
adds the points' terms in an order that changes from call to call. Each ICP iteration's
step then differs in its last bits, and over a few dozen iterations, a Tukey kernel and a
correspondence distance that points cross, the ends differ by micrometres: one standing
core's scan, estimated four times from the same state, gave centroids 5 µm apart, and a
whole run's trajectory and verdict with them (a scan that matched in one run matched
nothing in the next). On one thread the order is fixed. The clouds ICP registers here are
small (10^2-10^4 points), so a second thread saves ~2 % at most (measured: 3.6 ms a
900-point call either way, 42 vs 43 ms at 10^4 under load).

The limit is process-wide (``open3d.utility.set_max_threads``), so it holds only while a
registration runs, and the simulator's ray casting keeps every core between them.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import open3d as o3d

__all__ = ["one_thread"]

_LOCK = threading.Lock()
_DEPTH = 0  # registrations in progress, over every Python thread


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Open3D limited to one thread within (nested and concurrent uses count: the limit goes
    once the last one leaves). ~1 µs each way."""
    global _DEPTH
    with _LOCK:
        if _DEPTH == 0:
            o3d.utility.set_max_threads(1)
        _DEPTH += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH -= 1
            if _DEPTH == 0:
                o3d.utility.set_max_threads(0)  # Open3D's default: every core
