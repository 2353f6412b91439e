"""``/viewer/``: the viser scene, served by the app behind its token check.

Viser listens on loopback only (``LiveScene``) and answers only requests that carry this
process's secret (``viser_guard``), which only this proxy sends; the proxy forwards its client's
HTTP GETs and its WebSocket both ways, after the same token lookup as the API (the bearer
header or the console's HttpOnly cookie: an iframe sends no headers of its own). The client
opens its WebSocket on its page's URL with the scheme swapped and the trailing slash
dropped, i.e. ``ws(s)://HOST/viewer``; ``/viewer/…`` WebSockets are accepted too.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import weakref
from typing import Annotated, cast

import httpx
from fastapi import APIRouter, Path, Request, Response, WebSocket
from fastapi.responses import RedirectResponse
from fastapi.security import HTTPAuthorizationCredentials
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import WebSocketException
from websockets.typing import Subprotocol

from server.api.auth import Viewer, authenticate, role_rank
from server.api.browser import VIEWER_CSP, origin_of, own_origin
from server.api.problems import ProblemError
from server.services.scene import LiveScene
from server.store.models import TokenRole

log = logging.getLogger("octservo.api")

PREFIX = "/viewer"
#: Viser's own limit on a message (a render or a large point cloud).
MAX_MESSAGE_BYTES = 50 * 1024 * 1024
UPSTREAM_TIMEOUT_S = 10.0
#: Request headers worth passing on to viser (never the cookie or the bearer token).
_FORWARDED_REQUEST = ("accept", "accept-encoding", "user-agent")
_FORWARDED_RESPONSE = ("content-type", "content-encoding")
# RFC 6455 close codes: policy violation (no valid token) and server error (no upstream).
WS_POLICY_VIOLATION = 1008
WS_UPSTREAM_FAILED = 1011

router = APIRouter(include_in_schema=False)
_themed: weakref.WeakSet[LiveScene] = weakref.WeakSet()


def _scene(conn: Request | WebSocket) -> LiveScene | None:
    scene: LiveScene | None = conn.app.state.ctx.scene
    if scene is not None and scene not in _themed:
        # Embedded in the console: no viser logo or share button (its tunnel is another
        # host), and the control panel minimised so the scene fills the frame.
        scene.server.gui.configure_theme(show_logo=False, show_share_button=False)
        scene.server.gui.main_panel.minimize()
        _themed.add(scene)
    return scene


@router.get(PREFIX)
def viewer_root(user: Viewer) -> RedirectResponse:
    # The client's relative URLs resolve against a directory: /viewer/.
    return RedirectResponse(f"{PREFIX}/", status_code=307)


@router.get(PREFIX + "/{path:path}")
async def viewer_http(
    request: Request, user: Viewer, path: Annotated[str, Path(max_length=1000)]
) -> Response:
    """One file of viser's client (its page is a single self-contained ``index.html``)."""
    scene = _scene(request)
    if scene is None:
        raise ProblemError(503, "the 3D view is off on this server", kind="no-scene")
    url = httpx.URL(f"http://127.0.0.1:{scene.port}/{path}", query=request.url.query.encode())
    headers = {k: v for k, v in request.headers.items() if k in _FORWARDED_REQUEST}
    headers |= scene.upstream_headers
    try:
        async with (
            httpx.AsyncClient(timeout=UPSTREAM_TIMEOUT_S) as client,
            client.stream("GET", url, headers=headers) as upstream,
        ):
            # Raw bytes: viser gzips for a client that accepts it, and so do we.
            body = b"".join([chunk async for chunk in upstream.aiter_raw()])
            status = upstream.status_code
            passed = {k: upstream.headers[k] for k in _FORWARDED_RESPONSE if k in upstream.headers}
    except httpx.HTTPError as exc:
        raise ProblemError(502, f"the 3D view did not answer: {exc}", kind="viewer-down") from None
    etag = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
    cache = {"ETag": etag, "Cache-Control": "private, no-cache", "Vary": "Accept-Encoding"}
    if status == 200 and request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=cache)
    if status == 200:
        passed |= cache
    if passed.get("content-type", "").startswith("text/html"):
        passed["Content-Security-Policy"] = VIEWER_CSP
    return Response(body, status_code=status, headers=passed)


def _same_origin(websocket: WebSocket) -> bool:
    """A browser always sends Origin on a WebSocket; another site's page (or another port's:
    the same site, so SameSite=Strict lets the cookie through) must not ride on a user's
    cookie."""
    origin = websocket.headers.get("origin")
    if origin is None:  # not a browser (a script with a bearer token)
        return True
    own = own_origin(websocket.scope)
    return own is not None and origin_of(origin) == own


async def _authorized(websocket: WebSocket) -> bool:
    header = websocket.headers.get("authorization", "")
    scheme, _, secret = header.partition(" ")
    credentials = (
        HTTPAuthorizationCredentials(scheme=scheme, credentials=secret.strip())
        if scheme.lower() == "bearer" and secret.strip()
        else None
    )
    try:
        # A WebSocket has the cookies, headers and app that authenticate() reads.
        principal = await run_in_threadpool(authenticate, cast(Request, websocket), credentials)
    except ProblemError:
        return False
    return role_rank(principal.role) >= role_rank(TokenRole.VIEWER)


@router.websocket(PREFIX)
@router.websocket(PREFIX + "/{path:path}")
async def viewer_websocket(websocket: WebSocket) -> None:
    """Viser's state stream, both ways, frame for frame."""
    if not _same_origin(websocket) or not await _authorized(websocket):
        await websocket.close(code=WS_POLICY_VIOLATION)  # before accept: a 403 handshake
        return
    scene = _scene(websocket)
    if scene is None:
        await websocket.close(code=WS_UPSTREAM_FAILED)
        return
    try:
        upstream = await connect(
            f"ws://127.0.0.1:{scene.port}",
            additional_headers=scene.upstream_headers,
            subprotocols=[Subprotocol(p) for p in websocket.scope.get("subprotocols", [])],
            max_size=MAX_MESSAGE_BYTES,
            compression=None,
            open_timeout=UPSTREAM_TIMEOUT_S,
        )
    except (OSError, WebSocketException, TimeoutError) as exc:
        log.warning("the viewer's upstream WebSocket failed: %s", exc)
        await websocket.close(code=WS_UPSTREAM_FAILED)
        return
    async with upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        await _pump(websocket, upstream)


async def _pump(websocket: WebSocket, upstream: ClientConnection) -> None:
    """Forward frames both ways until either side closes, then close the other."""

    async def downstream_to_upstream() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    async def upstream_to_downstream() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [
        asyncio.create_task(downstream_to_upstream()),
        asyncio.create_task(upstream_to_downstream()),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        # A closed peer ends its pump with an error: that is how the proxy hears of it.
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        if websocket.client_state is WebSocketState.CONNECTED:
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await websocket.close()
