"""The pose pipeline's one thread pool: the surface stage's A-scan slices (both
implementations), ICP's normals (``icp_normals``) and the match check's uncertainty
(``verify``) run on it, never at once within one estimate, so one pool of the usable cores
serves them all."""

from __future__ import annotations

import atexit
import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

_R = TypeVar("_R")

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


def begun(f: Callable[..., _R], *args: Any, **kwargs: Any) -> Future[_R]:
    """``f(*args, **kwargs)`` begun on the pool where it has another thread (this one goes on
    beside it), else done here: a future either way. Never from a task on the pool itself
    (one waiting on another could hold every thread)."""
    workers = default_workers()
    if workers >= 2:
        return shared_pool(workers).submit(f, *args, **kwargs)
    done: Future[_R] = Future()
    done.set_result(f(*args, **kwargs))
    return done
