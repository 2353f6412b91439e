"""The pose pipeline's one thread pool: the surface stage's A-scan slices (both
implementations), the plate's motion read beside the segmentation's components (``beside``)
and ICP's normals (``icp_normals``) run on it, never at once within one estimate, so one pool
of the usable cores serves them all."""

from __future__ import annotations

import atexit
import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

_T = TypeVar("_T")

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0


def shared_pool(workers: int) -> ThreadPoolExecutor:
    """A module-wide pool, grown when a caller asks for more threads."""
    global _POOL, _POOL_SIZE
    if _POOL is None or workers > _POOL_SIZE:
        if _POOL is not None:
            _POOL.shutdown(wait=False)
        else:
            atexit.register(_shutdown)
        _POOL, _POOL_SIZE = ThreadPoolExecutor(workers, thread_name_prefix="surface"), workers
    return _POOL


def _shutdown() -> None:
    """At the interpreter's exit: let the pool's threads go (without waiting for them)."""
    if _POOL is not None:
        _POOL.shutdown(wait=False)


def default_workers() -> int:
    """Threads for surface extraction: the usable cores, at most 4 (memory-bound beyond)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def beside(func: Callable[[], _T]) -> Future[_T]:
    """``func`` started on the pool, to run beside the caller's next step (on one usable
    core: run now, its result or exception held in the future all the same)."""
    if default_workers() > 1:
        return shared_pool(default_workers()).submit(func)
    done: Future[_T] = Future()
    try:
        done.set_result(func())
    except Exception as exc:  # handed to the caller's ``result()``, as the pool's would be
        done.set_exception(exc)
    return done
