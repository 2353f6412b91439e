"""The statuses an operation answers beyond its own code's: the middleware's and the edge
checks', which its decorator cannot list (issue 22: 11 such statuses were answered and not
documented). ``edge_responses`` says, for one operation of the document, which statuses it
can answer and why; ``build_openapi`` merges them in (a route's own description of a
status wins) and drops what it cannot answer (a 401 where no token is taken, a 422 where
nothing is validated).

What answers what (``tests/api/test_api_contract.py`` holds the document to it, schemathesis's
status-code conformance to the live answers):

- every request: 431 (``HeaderLimitMiddleware``), 503 (a store that cannot be read or
  written, ``storage_faults``; uvicorn past its connection limit);
- a token: 401 (none, unknown, revoked), 403 (a weaker role);
- a write (POST, PUT, PATCH, DELETE): 400 (not UTF-8 JSON, JSON nested too deep, a bad
  ``Idempotency-Key``), 403 (cross-origin with the console's cookie, ``browser``), 408 (a
  body that stops arriving) and 413 (too large: ``BodyLimitMiddleware``), 415 (a body that
  is not JSON, ``body_check``), 422 (a body where none is taken), 507 (a full disk);
- an idempotent POST: 409 (its key's first request still runs), 422 (its key was used with
  another request);
- a parameter or a body: 422 (validation);
- a biopsy's stored files: 500 (a file missing or changed: restore it from a backup).
"""

from __future__ import annotations

from typing import Any

from server.api.body_check import UNCHECKED
from server.api.middleware import (
    BODY_STALL_TIMEOUT_S,
    IDEMPOTENCY_EXEMPT,
    MAX_HEADER_BYTES,
    MAX_HEADER_COUNT,
    MAX_JSON_DEPTH,
)

__all__ = ["edge_responses", "unanswerable"]

WRITES = frozenset({"post", "put", "patch", "delete"})
#: Writes that store nothing before they answer (a disk cannot be full for them): the
#: session cookie's, and the emergency stop (its audit is written after the answer).
_NOTHING_STORED = frozenset(
    {("post", "/api/v1/session"), ("delete", "/api/v1/session"), ("post", "/api/v1/robot/stop")}
)
#: Operations that read a biopsy's stored files (checked against their SHA-256, or fetched
#: from the archive and checked against its manifest).
_READS_BIOPSY_FILES = frozenset(
    {
        ("post", "/api/v1/samples/{sample_id}/biopsies"),  # a follow-up: its reference's cloud
        ("post", "/api/v1/biopsies/{biopsy_id}/reposition"),
        ("post", "/api/v1/scene/followup"),
        *(
            ("get", f"/api/v1/biopsies/{{biopsy_id}}/{what}")
            for what in (
                "volume",
                "cloud.ply",
                "slices",
                "grid",
                "comparison",
                "comparison/slices",
                "comparison/map",
            )
        ),
    }
)

_WORDS: dict[str, str] = {
    "431": f"the request has more than {MAX_HEADER_COUNT} headers or more than "
    f"{MAX_HEADER_BYTES // 1024} KiB of them",
    "503": "the store cannot be read or written now, or the server is at its connection "
    "limit: retry after Retry-After",
    "401": "no token, or one that is unknown or revoked",
    "403": "the token's role is too weak, or a change made with the console's cookie did "
    "not come from the console's own page (cross-origin)",
    "403-write": "a change made with the console's cookie did not come from the console's "
    "own page (cross-origin)",
    "400": f"the body is not UTF-8 JSON or nests deeper than {MAX_JSON_DEPTH} levels, or the "
    "Idempotency-Key is not 1-255 printable ASCII characters",
    "408": f"the body stopped arriving (nothing for {BODY_STALL_TIMEOUT_S:g} s): send it again",
    "413": "the body is larger than this route takes",
    "415": "the body's Content-Type is not application/json",
    "422": "validation: a parameter or the body is not what the document says (each field "
    "named in errors)",
    "422-idempotent": "validation, or this Idempotency-Key was first used with another request",
    "409-idempotent": "the first request with this Idempotency-Key is still running: retry "
    "after Retry-After",
    "507": "the data disk is full: an admin frees space (DELETE /api/v1/biopsies/{id})",
    "500": "a stored file of the biopsy is missing or does not match its recorded SHA-256: "
    "an admin restores it from a backup",
}


def _takes_parameters(operation: dict[str, Any]) -> bool:
    return any(p.get("name") != "Idempotency-Key" for p in operation.get("parameters", []))


def edge_responses(path: str, method: str, operation: dict[str, Any]) -> dict[str, str]:
    """Status → why, for each status ``operation`` can answer outside its own code."""
    out = {"431": _WORDS["431"], "503": _WORDS["503"]}
    token = bool(operation.get("security"))
    if token:
        out |= {"401": _WORDS["401"], "403": _WORDS["403"]}
    write = method in WRITES
    body = operation.get("requestBody", {}).get("content", {})
    if write:
        out |= {"400": _WORDS["400"], "408": _WORDS["408"], "413": _WORDS["413"]}
        out.setdefault("403", _WORDS["403-write"])
        if path not in UNCHECKED and "multipart/form-data" not in body:
            out |= {"415": _WORDS["415"], "422": _WORDS["422"]}  # a body it does not take
        if (method, path) not in _NOTHING_STORED:
            out["507"] = _WORDS["507"]
    if body or _takes_parameters(operation):
        out["422"] = _WORDS["422"]
    if method == "post" and path not in IDEMPOTENCY_EXEMPT:
        out |= {"409": _WORDS["409-idempotent"], "422": _WORDS["422-idempotent"]}
    if (method, path) in _READS_BIOPSY_FILES:
        out["500"] = _WORDS["500"]
    return out


def unanswerable(path: str, method: str, operation: dict[str, Any]) -> set[str]:
    """Statuses a router's shared ``responses=`` gave ``operation`` that it cannot answer: a
    401 without a token, a 422 with nothing to validate."""
    edges = edge_responses(path, method, operation)
    out = set()
    if not operation.get("security"):
        out.add("401")
        if "403" not in edges:
            out.add("403")
    if "422" not in edges:
        out.add("422")
    return out
