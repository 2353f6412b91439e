"""The stop door's first look at a new connection's bytes (``server/api/stop_door.py``):
wait for more, hand it to the event loop, or answer the stop lane's request it carries."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import h11

from server.api.stop_answer import stop_scope

__all__ = ["MAX_HEAD_BYTES", "STOP_PREFIX", "Triage", "could_stop", "triage"]

#: A stop's request head is far shorter (a token, a cookie, a browser's headers).
MAX_HEAD_BYTES = 16 * 1024
#: What a stop lane's request starts with (``server.api.inflight.STOP_LANE``).
STOP_PREFIX = b"POST /api/v1/"

#: A stop lane's request line (``server.api.inflight.STOP_LANE``), the query aside.
_STOP_LINE = re.compile(
    rb"POST /api/v1/(?:robot/stop|jobs/[0-9]+/stop)(?:\?[^ ]*)? HTTP/1\.[01]\r?\n"
)
#: A header that declares a body (what ``in_stop_lane`` refuses), in a lowercased head.
_BODY_HEADER = re.compile(rb"\n(?:transfer-encoding:|content-length:[ \t]*0*[1-9])")


def could_stop(data: bytes) -> bool:
    """A cheap first look: a stop lane's request line, no header that declares a body in
    what came of the head (h11 and ``in_stop_lane`` decide on what passes it)."""
    end = data.find(b"\r\n\r\n")
    head = (data if end < 0 else data[:end]).lower()
    return _STOP_LINE.match(data) is not None and _BODY_HEADER.search(head) is None


Triage = tuple[str, dict[str, Any] | None, h11.Connection | None, int]
"""``("wait" | "pass" | "stop", scope, its h11 connection, bytes of its head)``."""


def triage(data: bytes, *, admits: Callable[[dict[str, Any]], bool], peer: Any) -> Triage:
    """What to do with a new connection whose first bytes are ``data``: ``wait`` for more,
    ``pass`` it to the event loop, or answer the ``stop`` whose scope it returns."""
    head = data[: len(STOP_PREFIX)]
    if not STOP_PREFIX.startswith(head):
        return "pass", None, None, 0
    if b"\n" in data and not could_stop(data):
        return "pass", None, None, 0  # a flood's own POSTs, at a few µs each (no h11)
    conn = h11.Connection(h11.SERVER, max_incomplete_event_size=MAX_HEAD_BYTES)
    try:
        conn.receive_data(data)
        event = conn.next_event()
    except h11.RemoteProtocolError:
        return "pass", None, None, 0  # the event loop answers it as ever (a 400)
    if event is h11.NEED_DATA:
        return ("wait" if len(data) < MAX_HEAD_BYTES else "pass"), None, None, 0
    if not isinstance(event, h11.Request):
        return "pass", None, None, 0
    scope = stop_scope(event, peer=peer)
    if scope is None or not admits(scope):
        return "pass", None, None, 0
    return "stop", scope, conn, len(data) - len(conn.trailing_data[0])
