"""Liveness, metrics, the console's entry page (and its token login), offline API docs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse

from server.api import schemas
from server.api.auth import COOKIE_NAME, Viewer
from server.api.deps import Ctx
from server.api.metrics import CONTENT_TYPE
from server.api.problems import ProblemError, openapi_problem_responses
from server.api.settings import VERSION
from server.store import repository as repo

#: The console's static files (the repository's ``web/`` folder).
WEB_DIR = Path(__file__).resolve().parents[3] / "web"
SWAGGER_DIR = WEB_DIR / "vendor" / "swagger-ui"
SWAGGER_URL = "/vendor/swagger-ui"

router = APIRouter()


@router.get("/api/v1/health", response_model=schemas.Health, tags=["health"])
def health() -> schemas.Health:
    """Liveness: the server is up. No token needed."""
    return schemas.Health(status="ok", version=VERSION)


@router.get(
    "/metrics",
    tags=["health"],
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus text format"},
        **openapi_problem_responses(401, 403),
    },
)
def metrics(ctx: Ctx, user: Viewer) -> Response:
    """Prometheus metrics: servo iteration period, stage timings, job counts by state, the
    current error. Role: viewer (a scrape config sends the token as a bearer)."""
    return Response(ctx.metrics.render(), media_type=CONTENT_TYPE)


@router.get("/", include_in_schema=False, response_model=None)
def index(ctx: Ctx, token: Annotated[str | None, Query(max_length=200)] = None) -> Response:
    """The console page. ``/?token=…`` (the login URL ``octservo serve`` prints) stores the
    token in an HttpOnly cookie and redirects to ``/``, so that the secret leaves the address
    bar and the browser's history."""
    if token is not None:
        with ctx.db.session() as session:
            known = repo.lookup_token(session, token) is not None
        if not known:
            raise ProblemError(
                401, "the login token is unknown or revoked; ask an admin for a new one"
            )
        redirect = RedirectResponse("/", status_code=303)
        redirect.set_cookie(
            COOKIE_NAME, token, httponly=True, samesite="strict", max_age=30 * 24 * 3600
        )
        return redirect
    return FileResponse(WEB_DIR / "index.html", media_type="text/html")


@router.get("/docs", include_in_schema=False)
def docs(request: Request) -> HTMLResponse:
    """Swagger UI from the vendored assets (lab networks are offline: no CDN)."""
    return get_swagger_ui_html(
        openapi_url=request.app.openapi_url,
        title="octservo API",
        swagger_js_url=f"{SWAGGER_URL}/swagger-ui-bundle.js",
        swagger_css_url=f"{SWAGGER_URL}/swagger-ui.css",
        swagger_favicon_url=f"{SWAGGER_URL}/favicon-32x32.png",
        swagger_ui_parameters={"persistAuthorization": False},
    )
