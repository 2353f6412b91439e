"""Trace points in an ``octservo serve`` process, for ``octservo bench estop``: when the
stop door took a stop, when the simulated hexapod was told to halt, when and how long each
audit write took, when the app made the door's answer, and every cyclic
collection over ``GC_SHOWN_S`` (``gc.callbacks``), as ``CLOCK_MONOTONIC`` instants (one
clock for every process of the host: the bench compares them with its own). A thread writes
them to a JSON-lines file every ``FLUSH_S``; the hooks themselves only append to a list.

Run as the bench runs it: ``python -c "from server.bench.estop_trace import main; main()"
TRACE.jsonl serve ARGS...`` (the CLI as a user starts it, these hooks installed first)."""

from __future__ import annotations

import functools
import gc
import json
import runpy
import sys
import threading
import time
from typing import Any

__all__ = ["GC_SHOWN_S", "install", "main"]

#: Collections shorter than this are not written (the young ones: tens of microseconds).
GC_SHOWN_S = 0.002
FLUSH_S = 0.3

_events: list[list[Any]] = []


def _event(what: str, t_s: float, **detail: Any) -> None:
    _events.append([t_s, what, threading.current_thread().name, detail])


def _gc_hook() -> Any:
    began: dict[str, float] = {}

    def hook(phase: str, info: dict[str, Any]) -> None:
        now = time.monotonic()
        if phase == "start":
            began["t"] = now
            return
        t0 = began.get("t", now)
        if now - t0 >= GC_SHOWN_S:
            _event("gc", t0, gen=info["generation"], ms=(now - t0) * 1e3)

    return hook


def _timed(owner: Any, name: str, what: str) -> None:
    """``owner.name`` (a function) traced: its start, and its length in ms."""
    inner = getattr(owner, name)

    @functools.wraps(inner)
    def traced(*args: Any, **kwargs: Any) -> Any:
        t0 = time.monotonic()
        try:
            return inner(*args, **kwargs)
        finally:
            _event(what, t0, ms=(time.monotonic() - t0) * 1e3)

    setattr(owner, name, traced)


def _dump(path: str) -> None:
    with open(path, "a", encoding="utf-8") as f:
        while True:
            time.sleep(FLUSH_S)
            n = len(_events)
            batch, _events[:n] = _events[:n], []
            for e in batch:
                f.write(json.dumps(e) + "\n")
            f.flush()


def _answered(owner: Any, name: str) -> None:
    """``owner.name`` (a coroutine function: the app run for the door's stop) traced as
    ``answered`` when it returns (the answer made, to be written to the socket)."""
    inner = getattr(owner, name)

    @functools.wraps(inner)
    async def traced(*args: Any, **kwargs: Any) -> Any:
        t0 = time.monotonic()
        try:
            return await inner(*args, **kwargs)
        finally:
            _event("answered", time.monotonic(), ms=(time.monotonic() - t0) * 1e3)

    setattr(owner, name, traced)


def install(path: str) -> None:
    """The hooks, and the thread that writes them to ``path``: the door's take of a stop
    (its head read), the halt, the audit kept on disk, the door's answer made."""
    from server.api import stop_answer, stop_door
    from server.devices.sim import hexapod
    from server.services import robot_audit

    gc.callbacks.append(_gc_hook())
    _timed(stop_door.StopDoor, "_take", "take")
    _timed(hexapod.SimulatedHexapod, "stop", "halt")
    _timed(robot_audit, "keep_stop_audit", "audit")
    _answered(stop_answer, "_run_app")
    threading.Thread(target=_dump, args=(path,), name="estop-trace", daemon=True).start()


def main() -> None:
    """``TRACE serve ARGS...``: the hooks to TRACE, then the CLI with the rest."""
    path, *rest = sys.argv[1:]
    install(path)
    sys.argv = ["octservo", *rest]
    runpy.run_module("server.cli", run_name="__main__", alter_sys=True)
