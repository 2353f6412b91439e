"""The operator console: its static files, its few routes and the ``/viewer/`` proxy.

``GET /`` (``routers/system.py``) serves ``web/index.html``; its scripts, styles and fonts
are under ``/console/``. Everything the page loads comes from the app itself (lab networks
are often offline; the page's Content-Security-Policy allows no other host).
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api import viewer_proxy
from server.api.routers import console
from server.api.routers.system import WEB_DIR

__all__ = ["CONSOLE_URL", "install_console"]

CONSOLE_URL = "/console"


class _NoCache:
    """``Cache-Control: no-cache`` on the console's files: a browser revalidates them (by
    ETag, cheap) so that an upgraded server never runs with yesterday's scripts."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                message.setdefault("headers", []).append((b"cache-control", b"no-cache"))
            await send(message)

        await self.app(scope, receive, send_with_header)


def install_console(app: FastAPI) -> None:
    """Mount the console's files at ``/console/``, its routes (session, grid, follow-up in
    the scene) and the token-checked reverse proxy of the viser scene at ``/viewer/``."""
    app.include_router(console.router)
    app.include_router(viewer_proxy.router)
    static = StaticFiles(directory=WEB_DIR, follow_symlink=False)
    app.mount(CONSOLE_URL, _NoCache(static), name="console")
