"""The OpenAPI document as a client generator reads it (``openapi-python-client`` without a
warning is the test, ``tests/api/test_openapi_client.py``).

FastAPI writes most of it; this module adds what the routes cannot say themselves: readable
``operationId``s (the route's function name: ``create_patient``, ``list_jobs``), one tag per
resource, every 4xx/5xx as ``application/problem+json``, the statuses the middleware and the
edge checks answer (``openapi_edges``) and the headers they handle out of the routes' sight
(``Idempotency-Key``, ``Location``, ``Retry-After``).

A binary download names its own media type first and ``application/octet-stream`` beside it
(the server answers with the latter when a client's ``Accept`` asks for it): generators know
the generic type, and a reader sees the real one.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute

from server.api.middleware import IDEMPOTENCY_EXEMPT, IDEMPOTENCY_KEY_PATTERN, MAX_KEY_LENGTH
from server.api.openapi_edges import edge_responses, unanswerable
from server.api.problems import PROBLEM_JSON

__all__ = [
    "BINARY",
    "TAGS",
    "binary_content",
    "build_openapi",
    "negotiated_media_type",
    "operation_id",
    "text_content",
]

BINARY = "application/octet-stream"
_BINARY_SCHEMA = {"type": "string", "format": "binary"}

#: One tag per resource, in the order the documentation lists them.
TAGS: list[dict[str, str]] = [
    {"name": "patients", "description": "Patients, registered by the LIMS."},
    {"name": "samples", "description": "A patient's samples."},
    {
        "name": "biopsies",
        "description": "Optical biopsies (C-scans): references, follow-ups, their downloads.",
    },
    {"name": "jobs", "description": "Servo jobs that put a sample back at a reference's pose."},
    {"name": "robot", "description": "The rig's devices and the hexapod."},
    {"name": "simulator", "description": "The simulated rig: placing a sample, its meshes."},
    {"name": "tokens", "description": "API tokens (admin)."},
    {"name": "audit", "description": "Who did what, when (admin)."},
    {"name": "console", "description": "What the browser console needs beyond the rest."},
    {"name": "system", "description": "Health and metrics."},
    {"name": "health", "description": "Liveness and readiness, for a process supervisor."},
]


def operation_id(route: APIRoute) -> str:
    """A route's ``operationId``: its function's name (snake_case, unique: a test holds
    them to it), which generated clients use as their function names."""
    return route.name


def binary_content(media_type: str, description: str) -> dict[str, Any]:
    """``responses={200: …}`` of a binary download in ``media_type``."""
    content = {media_type: {"schema": _BINARY_SCHEMA}}
    if media_type != BINARY:
        content[BINARY] = {"schema": _BINARY_SCHEMA}
    return {"description": description, "content": content}


def text_content(media_type: str, description: str) -> dict[str, Any]:
    """``responses={200: …}`` of a text answer (CSV, an event stream, metrics)."""
    return {"description": description, "content": {media_type: {"schema": {"type": "string"}}}}


def negotiated_media_type(request: Request, media_type: str) -> str:
    """``media_type``, or ``application/octet-stream`` when the client's ``Accept`` names
    the latter and not the former (as ``binary_content`` documents)."""
    accept = request.headers.get("accept", "").lower()
    offered = {part.split(";", 1)[0].strip() for part in accept.split(",")}
    return BINARY if BINARY in offered and media_type not in offered else media_type


_STRING = {"type": "string"}
_IDEMPOTENCY_KEY = {
    "name": "Idempotency-Key",
    "in": "header",
    "required": False,
    "description": "Makes a retry safe: the same key (from the same token, with the same "
    "request) gets the first successful answer again, marked Idempotent-Replayed; the same "
    "key with another request is a 422. Kept for a day.",
    "schema": {
        "type": "string",
        "minLength": 1,
        "maxLength": MAX_KEY_LENGTH,
        "pattern": IDEMPOTENCY_KEY_PATTERN,
    },
}
_LOCATION = {"description": "the created resource's URL", "schema": _STRING}
_REPLAYED = {
    "description": "'true' when this is the stored answer to an earlier request with the "
    "same Idempotency-Key",
    "schema": _STRING,
}
_RETRY_AFTER = {
    "description": "seconds to wait before retrying (sent with a 409 'rig-busy' or "
    "'idempotency-key-in-progress', a 429, a 503 the store may recover from)",
    "schema": {"type": "integer"},
}


def _add_headers(path: str, method: str, operation: dict[str, Any]) -> None:
    responses = operation.get("responses", {})
    idempotent = method == "post" and path not in IDEMPOTENCY_EXEMPT
    if idempotent:
        operation.setdefault("parameters", []).append(dict(_IDEMPOTENCY_KEY))
    for code, response in responses.items():
        headers = response.setdefault("headers", {})
        if code in ("201", "202"):
            headers["Location"] = _LOCATION
        if idempotent and code.startswith("2"):
            headers["Idempotent-Replayed"] = _REPLAYED
        if code in ("409", "429", "503"):
            headers["Retry-After"] = _RETRY_AFTER
        if not headers:
            del response["headers"]


def _edges(path: str, method: str, operation: dict[str, Any]) -> None:
    """The statuses the middleware and the edge checks answer (``openapi_edges``); a route's
    own description of one stays."""
    responses = operation.setdefault("responses", {})
    for code in unanswerable(path, method, operation):
        responses.pop(code, None)
    for code, why in edge_responses(path, method, operation).items():
        responses.setdefault(code, {"description": why})
    operation["responses"] = dict(sorted(responses.items()))


def _problems(operation: dict[str, Any]) -> None:
    ref = {"$ref": "#/components/schemas/Problem"}
    for code, response in operation.get("responses", {}).items():
        if code.isdigit() and int(code) >= 400:
            response["content"] = {PROBLEM_JSON: {"schema": ref}}
            if code == "422":
                response["description"] = "Validation error"


def build_openapi(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI document (built once)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
        tags=app.openapi_tags,
    )
    for path, path_item in schema.get("paths", {}).items():
        for method, operation in path_item.items():
            _edges(path, method, operation)
            _problems(operation)
            _add_headers(path, method, operation)
    components = schema.get("components", {}).get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        components.pop(unused, None)
    app.openapi_schema = schema
    return schema
