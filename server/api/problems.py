"""Errors as RFC 9457 problem details (``application/problem+json``).

Every 4xx and 5xx the API answers is a problem: ``type`` (a URN naming the kind of problem),
``title`` (the HTTP reason phrase), ``status``, ``detail`` (what went wrong and what to do),
``instance`` (the request path); validation problems add ``errors``, one per offending field.
An unexpected exception is logged with its traceback and answered with a bare 500 problem:
no internals reach the client.
"""

from __future__ import annotations

import http
import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import iter_route_contexts
from pydantic import BaseModel, Field, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse, Response
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api import validation_words
from server.rigs import RigBusyError
from server.services.errors import (
    Conflict,
    DeviceFailure,
    InsufficientStorage,
    NotFound,
    ServiceError,
    StorageRefused,
    Unprocessable,
)
from server.store.errors import (
    ConflictError,
    ImmutableBiopsyError,
    NotFoundError,
)

log = logging.getLogger("octservo.api")

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:octservo:problem:"
#: FastAPI's HTTPException detail when reading or parsing a body failed.
FASTAPI_BODY_PARSE_ERROR = "There was an error parsing the body"


class FieldError(BaseModel):
    """One offending field of a request."""

    field: str = Field(description="where: 'body.translation_mm.0', 'query.limit', …")
    message: str
    type: str = Field(description="pydantic's error type, e.g. 'greater_than'")
    label: str | None = Field(
        default=None,
        description="the console form's label of the field ('Translation gain λt', 'Control "
        "step Δt'), where a form has it",
    )

    @model_validator(mode="after")
    def _labelled(self) -> FieldError:
        if self.label is None:
            self.label = validation_words.label_of(self.field)
        return self


class Problem(BaseModel):
    """An RFC 9457 problem document."""

    type: str = Field(default="about:blank", description="URI naming the kind of problem")
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[FieldError] | None = None


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        kind: str | None = None,
        headers: Mapping[str, str] | None = None,
        errors: Sequence[FieldError] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.kind = kind
        self.headers = dict(headers or {})
        self.errors = list(errors) if errors is not None else None
        self.extra = dict(extra or {})
        """RFC 9457 extension members (JSON values), beside the standard ones."""


def not_found(what: str, ident: object) -> ProblemError:
    return ProblemError(404, f"there is no {what} {ident}", kind="not-found")


def conflict(detail: str, *, kind: str = "conflict") -> ProblemError:
    return ProblemError(409, detail, kind=kind)


#: The seconds a 409 ``rig-busy`` asks a client to wait (``Retry-After``): a reference or
#: a placement takes seconds; a servo job longer (follow it, or stop it, rather than retry).
RIG_BUSY_RETRY_AFTER_S = 5


def rig_busy(exc: Exception) -> ProblemError:
    """The 409 ``rig-busy`` problem of a ``RigBusyError``, with ``Retry-After``."""
    return ProblemError(
        409,
        f"{exc}; retry in {RIG_BUSY_RETRY_AFTER_S} s, or once it has ended (a running servo "
        "job is at GET /api/v1/jobs?state=running)",
        kind="rig-busy",
        headers={"Retry-After": str(RIG_BUSY_RETRY_AFTER_S)},
    )


def unprocessable(detail: str, *, kind: str = "invalid-request") -> ProblemError:
    return ProblemError(422, detail, kind=kind)


#: The HTTP status of each kind of a use case's refusal (``server.services.errors``).
SERVICE_STATUS: dict[type[ServiceError], int] = {
    NotFound: 404,
    Conflict: 409,
    Unprocessable: 422,
    DeviceFailure: 503,
    StorageRefused: 503,
    InsufficientStorage: 507,
}


def service_problem(exc: ServiceError) -> ProblemError:
    """The problem of a use case's refusal: its status by its class, its kind, its words, a
    ``Retry-After`` when waiting helps, its facts as extension members."""
    status = next(SERVICE_STATUS[c] for c in type(exc).__mro__ if c in SERVICE_STATUS)
    headers = {} if exc.retry_after_s is None else {"Retry-After": str(exc.retry_after_s)}
    return ProblemError(status, exc.detail, kind=exc.kind, headers=headers, extra=exc.extra)


def _title(status: int) -> str:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def problem_response(
    request_path: str | None,
    status: int,
    detail: str,
    *,
    kind: str | None = None,
    headers: Mapping[str, str] | None = None,
    errors: Sequence[FieldError] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> JSONResponse:
    body = Problem(
        type=TYPE_PREFIX + kind if kind else "about:blank",
        title=_title(status),
        status=status,
        detail=detail,
        instance=request_path,
        errors=list(errors) if errors is not None else None,
    )
    members = body.model_dump(exclude_none=True)
    members = {k: v for k, v in (extra or {}).items() if k not in members} | members
    return JSONResponse(
        members,
        status_code=status,
        headers=dict(headers or {}),
        media_type=PROBLEM_JSON,
    )


def _field_errors(exc: RequestValidationError) -> list[FieldError]:
    # In words (``validation_words``): the field without pydantic's union branch names, what
    # it must be, and only a number echoed back (a string may be huge, or a misplaced secret).
    return [
        FieldError(
            field=validation_words.field_of(e.get("loc", ())),
            message=validation_words.words(e),
            type=str(e.get("type", "value_error")),
        )
        for e in exc.errors()
    ]


async def _on_problem(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ProblemError)
    return problem_response(
        request.url.path,
        exc.status,
        exc.detail,
        kind=exc.kind,
        headers=exc.headers,
        errors=exc.errors,
        extra=exc.extra,
    )


async def _on_service_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError)
    return await _on_problem(request, service_problem(exc))


async def _on_rig_busy(request: Request, exc: Exception) -> Response:
    return await _on_problem(request, rig_busy(exc))


async def _on_validation(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    errors = _field_errors(exc)
    if any(e.type == "json_invalid" for e in errors):
        return problem_response(
            request.url.path,
            400,
            "the request body is not valid JSON (NaN and Infinity are not JSON either)",
            kind="malformed-json",
            errors=errors,
        )
    return problem_response(
        request.url.path,
        422,
        validation_words.detail([(e.field, e.message) for e in errors]),
        kind="validation",
        errors=errors,
    )


async def _on_http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    given: object = exc.detail  # typed str, but FastAPI's HTTPException takes any detail
    detail = given if isinstance(given, str) else _title(exc.status_code)
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"there is no resource at {request.url.path}"
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405:
        allowed = allowed_methods(request)
        headers["Allow"] = ", ".join(allowed)
        detail = (
            f"{request.method} is not allowed on {request.url.path}; it takes {', '.join(allowed)}"
        )
    kind = None
    if exc.status_code == 400 and detail == FASTAPI_BODY_PARSE_ERROR:
        # FastAPI's answer to a body its parser gave up on (not a JSONDecodeError).
        kind = "malformed-body"
        detail = (
            "the request body could not be parsed; send JSON (application/json) or the "
            "form fields this route documents"
        )
    return problem_response(request.url.path, exc.status_code, detail, kind=kind, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """Every method the request's path takes: the ``Allow`` of a 405. Starlette names only
    the first route that matched the path (``Allow: POST`` for ``/api/v1/patients``, which
    takes GET too). OPTIONS is not among them: the API is same-origin and grants no CORS
    preflight, so OPTIONS is a method it does not take, a 405 as any other."""
    methods: set[str] = set()
    for route in iter_route_contexts(request.app.routes):
        methods_of = getattr(route, "methods", None)
        if methods_of and route.matches(request.scope)[0] is not Match.NONE:
            methods |= set(methods_of)
    return sorted(methods)


async def _on_not_found(request: Request, exc: Exception) -> Response:
    return problem_response(request.url.path, 404, str(exc), kind="not-found")


async def _on_conflict(request: Request, exc: Exception) -> Response:
    return problem_response(request.url.path, 409, str(exc), kind="conflict")


def install_problem_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ProblemError, _on_problem)
    app.add_exception_handler(ServiceError, _on_service_error)
    app.add_exception_handler(RigBusyError, _on_rig_busy)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(NotFoundError, _on_not_found)
    app.add_exception_handler(ConflictError, _on_conflict)
    app.add_exception_handler(ImmutableBiopsyError, _on_conflict)


class UnhandledErrorMiddleware:
    """The outermost guard: an exception nothing else handled is logged with its traceback
    and answered with a 500 problem that says nothing about the internals."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            log.exception("unhandled error in %s %s", scope.get("method"), scope.get("path"))
            if started:
                raise
            response = problem_response(
                scope.get("path"),
                500,
                "the server failed to handle this request; it has been logged",
                kind="internal",
            )
            await response(scope, receive, send)


def openapi_problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: these statuses answer with a Problem."""
    return {
        s: {
            "description": _title(s),
            "model": Problem,
            "content": {PROBLEM_JSON: {}},
        }
        for s in statuses
    }
