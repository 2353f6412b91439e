"""Requests in flight, bounded per address and in all, and the stop lane that never is.

A request past either bound gets a 503 problem with ``Retry-After`` and its connection is
closed (a flood of them holds nothing). The stop lane, a ``POST /api/v1/robot/stop`` or
``POST /api/v1/jobs/{id}/stop`` without a body, is neither counted nor refused: its routes
answer at once from memory (see ``server/api/connections.py`` for why nothing starves it). A
stop that sends a body is an ordinary request: the lane's own requests cannot be held open.
"""

from __future__ import annotations

import re

from starlette.types import ASGIApp, Receive, Scope, Send

from server.api.connections import peer_key
from server.api.problems import problem_response

__all__ = ["STOP_LANE", "InFlightLimitMiddleware", "in_stop_lane"]

#: The paths of the stop lane (POST, without a body).
STOP_LANE = re.compile(r"/api/v1/(?:robot/stop|jobs/[0-9]+/stop)")
#: ``Retry-After`` (s) of a 503 past the bounds (a stalled body is given up after 10 s).
BUSY_RETRY_AFTER_S = 5


def in_stop_lane(scope: Scope) -> bool:
    """A request of the stop lane: POST to a stop route, no body declared."""
    if scope["method"] != "POST" or STOP_LANE.fullmatch(scope["path"]) is None:
        return False
    for name, value in scope["headers"]:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() != b"0"):
            return False
    return True


class InFlightLimitMiddleware:
    """At most ``per_peer`` requests of one address and ``total`` in all in progress, the stop
    lane aside (see the module docstring). On the event loop only: no lock."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        per_peer: int,
        total: int,
        retry_after_s: int = BUSY_RETRY_AFTER_S,
    ) -> None:
        self.app = app
        self.per_peer = per_peer
        self.total = total
        self.retry_after_s = retry_after_s
        self.in_flight = 0
        self.by_peer: dict[str, int] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or in_stop_lane(scope):
            await self.app(scope, receive, send)
            return
        peer = peer_key(scope.get("client"))
        mine = self.by_peer.get(peer, 0)
        if mine >= self.per_peer or self.in_flight >= self.total:
            await self._refuse(scope, receive, send, peer=peer, mine=mine)
            return
        self.by_peer[peer] = mine + 1
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1
            left = self.by_peer[peer] - 1
            if left:
                self.by_peer[peer] = left
            else:
                del self.by_peer[peer]

    async def _refuse(
        self, scope: Scope, receive: Receive, send: Send, *, peer: str, mine: int
    ) -> None:
        if mine >= self.per_peer:
            who = f"{peer} has {mine} requests in progress, the most one address may have"
        else:
            who = f"the server has {self.in_flight} requests in progress, the most it takes"
        await problem_response(
            scope["path"],
            503,
            f"{who} at once; retry in {self.retry_after_s} s",
            kind="too-many-requests-in-progress",
            headers={"Retry-After": str(self.retry_after_s), "Connection": "close"},
        )(scope, receive, send)
