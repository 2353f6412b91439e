"""The stop lane (``server.services.runner.on_stop_lane``): a stop awaited on an ordinary
event loop runs on the lane's own threads (never on the loop: a controller's round trip);
on a loop that serves stops only (the stop door's) it runs on that loop's thread, with no
hand-off to the lane and back (each a wait for the GIL under a flood)."""

from __future__ import annotations

import asyncio
import threading

from server.services.runner import on_stop_lane, serves_stops_only


def _where() -> str:
    return threading.current_thread().name


def test_a_stop_runs_on_the_lane_from_an_ordinary_loop_and_inline_on_a_stops_only_loop() -> None:
    ordinary = asyncio.new_event_loop()
    try:
        assert ordinary.run_until_complete(on_stop_lane(_where)).startswith("octservo-stop")
    finally:
        ordinary.close()
    stops_only = asyncio.new_event_loop()
    serves_stops_only(stops_only)
    try:
        assert stops_only.run_until_complete(on_stop_lane(_where)) == _where()
    finally:
        stops_only.close()
