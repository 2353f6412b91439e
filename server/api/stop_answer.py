"""A stop lane's request read at the stop door (``server/api/stop_door.py``): its ASGI scope,
whether its token may stop, and its answer, from the app itself, written to its socket."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import urllib.parse
from collections.abc import Callable
from typing import Any

import h11
from starlette.datastructures import Headers
from starlette.requests import cookie_parser
from uvicorn.protocols.http.h11_impl import STATUS_PHRASES
from uvicorn.protocols.utils import get_client_addr, get_path_with_query_string

from server.api.auth import COOKIE_NAME, role_rank
from server.api.inflight import in_stop_lane
from server.store.models import TokenRole

__all__ = ["answer_stop", "cached_stopper", "stop_scope", "take_stop"]

access_log = logging.getLogger("uvicorn.access")
log = logging.getLogger("octservo.api")

#: How long a stop's answer may take to be written to its client.
SEND_TIMEOUT_S = 10.0


def stop_scope(event: h11.Request, *, peer: Any) -> dict[str, Any] | None:
    """The ASGI scope of ``event`` as uvicorn's h11 protocol makes it, if it is a stop lane's
    request (no body, no upgrade); else None."""
    target = bytes(event.target)
    raw_path, _, query = target.partition(b"?")
    headers = [(bytes(k).lower(), bytes(v)) for k, v in event.headers]
    scope: dict[str, Any] = {
        "type": "http",
        "asgi": {"version": "3.0", "spec_version": "2.3"},
        "http_version": event.http_version.decode("ascii"),
        "server": None,  # the door sets it
        "client": tuple(peer[:2]) if peer else None,
        "scheme": "http",
        "method": event.method.decode("ascii"),
        "root_path": "",
        "path": urllib.parse.unquote(raw_path.decode("ascii")),
        "raw_path": raw_path,
        "query_string": query,
        "headers": headers,
        "state": {},
    }
    if not in_stop_lane(scope) or any(k in (b"upgrade", b"expect") for k, _ in headers):
        return None
    return scope


def cached_stopper(tokens: Callable[[], Any]) -> Callable[[dict[str, Any]], bool]:
    """Whether a stop's token is in the cache (``tokens()``: the app's ``TokenCache``, None
    before it starts) with a role that may send it: operator for ``/robot/stop``, lims for a
    job's stop (the routes' ``OperatorNow`` and ``LimsNow``). Anything else goes the event
    loop's way, which answers it as ever (a miss there asks the database)."""

    def admits(scope: dict[str, Any]) -> bool:
        cache = tokens()
        if cache is None:
            return False
        headers = Headers(scope=scope)
        kind, _, secret = headers.get("authorization", "").partition(" ")
        secret = secret.strip() if kind.lower() == "bearer" else ""
        if not secret:
            secret = cookie_parser(headers.get("cookie", "")).get(COOKIE_NAME, "")
        principal = cache.get(secret) if secret else None
        if principal is None:
            return False
        need = TokenRole.OPERATOR if scope["path"].endswith("/robot/stop") else TokenRole.LIMS
        return role_rank(principal.role) >= role_rank(need)

    return admits


async def _run_app(app: Any, scope: dict[str, Any]) -> tuple[int, list[Any], bytes]:
    """``app``'s answer to ``scope`` (a request without a body): status, headers, body."""
    start: dict[str, Any] = {}
    body: list[bytes] = []
    given = False
    gone = asyncio.Event()

    async def receive() -> dict[str, Any]:
        nonlocal given
        if not given:
            given = True
            return {"type": "http.request", "body": b"", "more_body": False}
        await gone.wait()  # the answer is written before the connection closes
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        if message["type"] == "http.response.start":
            start.update(message)
        elif message["type"] == "http.response.body":
            body.append(message.get("body", b""))

    try:
        await app(scope, receive, send)
    except Exception:  # as uvicorn: a 500 when the app failed before it answered
        log.exception("the stop door's request failed")
        if not start:
            return 500, [(b"content-type", b"text/plain; charset=utf-8")], b"Internal Server Error"
    finally:
        gone.set()
    return int(start["status"]), list(start.get("headers", [])), b"".join(body)


async def answer_stop(
    app: Any,
    sock: socket.socket,
    conn: h11.Connection,
    scope: dict[str, Any],
    *,
    default_headers: list[tuple[bytes, bytes]],
    loop: asyncio.AbstractEventLoop,
) -> None:
    """Answer the stop of ``scope`` on ``sock`` (its head read off it) and close it."""
    try:
        status, headers, body = await _run_app(app, scope)
        names = {bytes(k).lower() for k, _ in headers}
        headers = [
            *[h for h in default_headers if h[0] not in names],
            *[(k, v) for k, v in headers if bytes(k).lower() != b"connection"],
            (b"connection", b"close"),
        ]
        if b"content-length" not in names:
            headers.append((b"content-length", str(len(body)).encode()))
        # uvicorn's status line and access line, word for word (its reason phrase, the query)
        response = h11.Response(status_code=status, headers=headers, reason=STATUS_PHRASES[status])
        out = conn.send(response) or b""
        out += (conn.send(h11.Data(data=body)) or b"") + (conn.send(h11.EndOfMessage()) or b"")
        await asyncio.wait_for(loop.sock_sendall(sock, out), SEND_TIMEOUT_S)
        http_scope: Any = scope  # uvicorn's HTTPScope TypedDict: this scope is one, as a dict
        access_log.info(
            '%s - "%s %s HTTP/%s" %d',
            get_client_addr(http_scope),
            scope["method"],
            get_path_with_query_string(http_scope),
            scope["http_version"],
            status,
            extra={"status_code": status},
        )
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
    except Exception:
        log.exception("the stop door could not answer a stop")
    finally:
        sock.close()


def take_stop(
    app: Any,
    fd: int,
    conn: h11.Connection,
    scope: dict[str, Any],
    *,
    head_bytes: int,
    default_headers: Callable[[], list[tuple[bytes, bytes]]],
    loop: asyncio.AbstractEventLoop,
    then: Callable[[], None],
) -> bool:
    """Read the stop's head off ``fd`` (peeked: all there; the socket is this call's) and
    answer it on ``loop`` (another thread's), then ``then()``; False when the client went with
    its request (nothing to answer: closed, ``then()`` called)."""
    sock = socket.socket(fileno=fd)
    try:
        scope["server"] = tuple(sock.getsockname()[:2])
        taken = sock.recv(head_bytes)
    except OSError:
        taken = b""
    if len(taken) != head_bytes:
        sock.close()
        then()
        return False

    async def answer() -> None:
        try:
            await answer_stop(app, sock, conn, scope, default_headers=default_headers(), loop=loop)
        finally:
            then()

    asyncio.run_coroutine_threadsafe(answer(), loop)
    return True
