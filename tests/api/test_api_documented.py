"""Every status an operation can answer is in the OpenAPI document (issue 22: 11 that the
middleware and the edge checks answer were not), and a method a path does not take is a
405 whose ``Allow`` names all the methods it does take (Starlette named the first route's).

Two views: what each route takes (a token, a body, parameters), read from the routes
themselves, says which statuses its operation must document; and the middleware's live
answers to edge requests (too many headers, a body too large, not JSON, cross-origin, a bad
Idempotency-Key) must each be documented for the operation that gave it. schemathesis's
conformance checks over generated requests are in ``test_api_fuzz.py``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, iter_route_contexts
from kits.api_testkit import Api, make_settings, running_app

from server.api.app import create_app
from server.api.auth import COOKIE_NAME
from server.api.body_check import UNCHECKED, body_kind
from server.api.middleware import IDEMPOTENCY_EXEMPT, MAX_HEADER_COUNT

WRITES = ("POST", "PUT", "PATCH", "DELETE")
#: Small body limits, so that a too large body is cheap to send.
LIMITS = {"max_json_bytes": 2048, "max_upload_bytes": 8192}
APP = create_app(make_settings(Path("unused"), **LIMITS))
SPEC = APP.openapi()
ROUTES = {
    (method, c.path): c
    for c in iter_route_contexts(APP.routes)
    if isinstance(c.original_route, APIRoute) and c.include_in_schema
    for method in c.methods
}
OPERATIONS = [
    (method.upper(), path, op)
    for path, item in SPEC["paths"].items()
    for method, op in item.items()
]
IDS = [f"{m} {p}" for m, p, _ in OPERATIONS]


def _dependants(d: Dependant) -> Iterator[Dependant]:
    yield d
    for sub in d.dependencies:
        yield from _dependants(sub)


def _takes_token(route: Any) -> bool:
    names = {getattr(d.call, "__name__", "") for d in _dependants(route.dependant)}
    return any(n.startswith("require_") for n in names)


def _takes_parameters(route: Any) -> bool:
    return any(
        d.path_params or d.query_params or d.header_params for d in _dependants(route.dependant)
    )


def expected(method: str, path: str) -> set[str]:
    """The statuses the route's operation must document, from what it takes."""
    route = ROUTES[(method, path)]
    out = {"431", "503"}
    if _takes_token(route):
        out |= {"401", "403"}
    kind = body_kind(route)
    if kind != "none" or _takes_parameters(route):
        out.add("422")
    if method in WRITES:
        out |= {"400", "403", "408", "413"}
        if path not in UNCHECKED and kind != "form":
            out |= {"415", "422"}
    if method == "POST" and path not in IDEMPOTENCY_EXEMPT:
        out |= {"409", "422"}
    return out


def test_the_operations_are_the_routes() -> None:
    assert {(m, p) for m, p, _ in OPERATIONS} == set(ROUTES)
    assert len(OPERATIONS) > 40


@pytest.mark.parametrize(("method", "path", "op"), OPERATIONS, ids=IDS)
def test_each_operation_documents_what_its_route_can_answer(
    method: str, path: str, op: dict[str, Any]
) -> None:
    documented = set(op["responses"])
    assert expected(method, path) <= documented, sorted(expected(method, path) - documented)
    if not _takes_token(ROUTES[(method, path)]):
        assert "401" not in documented  # no token asked: none refused
    for code, response in op["responses"].items():
        if int(code) >= 400:
            assert response["description"], (code, response)
            assert "application/problem+json" in response["content"], code


def test_the_storage_and_integrity_statuses_are_documented() -> None:
    ops = {(m, p): op for m, p, op in OPERATIONS}
    for key in [
        ("POST", "/api/v1/samples/{sample_id}/biopsies"),
        ("POST", "/api/v1/biopsies/{biopsy_id}/reposition"),
        ("DELETE", "/api/v1/biopsies/{biopsy_id}"),
        ("POST", "/api/v1/patients"),
    ]:
        assert {"503", "507"} <= set(ops[key]["responses"]), key
    for key in [
        ("GET", "/api/v1/biopsies/{biopsy_id}/volume"),
        ("GET", "/api/v1/biopsies/{biopsy_id}/cloud.ply"),
        ("GET", "/api/v1/biopsies/{biopsy_id}/comparison"),
    ]:
        assert "500" in ops[key]["responses"], key
    assert "Retry-After" in ops[("GET", "/api/v1/devices")]["responses"]["503"]["headers"]


def test_the_idempotency_key_states_what_it_may_hold() -> None:
    op = SPEC["paths"]["/api/v1/patients"]["post"]
    (key,) = [p for p in op["parameters"] if p["name"] == "Idempotency-Key"]
    assert key["schema"]["pattern"] == r"^[\x20-\x7e]+$"


# -- the live answers ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("documented"), **LIMITS)) as api:
        yield api


def _url(path: str) -> str:
    return re.sub(r"\{name\}", "fly", re.sub(r"\{\w+_id\}", "1", path))


def _edge_answers(api: Api, method: str, path: str) -> dict[str, int]:
    """What the edge of the server answers to requests each meant to be refused there."""
    url = _url(path)
    many = {f"X-Filler-{i}": "x" for i in range(MAX_HEADER_COUNT + 1)}
    answers = {"too many headers": api.request(method, url, headers=many).status_code}
    if method not in WRITES:
        return answers
    json = {"Content-Type": "application/json"}
    big = b"[" + b"0," * LIMITS["max_upload_bytes"] + b"0]"
    cookie = {"Cookie": f"{COOKIE_NAME}={api.tokens['admin']}", "Origin": "http://evil.example"}
    answers |= {
        "too large": api.request(method, url, content=big, headers=json).status_code,
        "not JSON": api.request(method, url, content=b"\xff", headers=json).status_code,
        "not UTF-8": api.request(
            method, url, content="{}".encode("utf-16"), headers=json
        ).status_code,
        "text/plain": api.request(
            method, url, content=b"x", headers={"Content-Type": "text/plain"}
        ).status_code,
        "cross-origin": api.request(method, url, role=None, json={}, headers=cookie).status_code,
        "too deep": api.request(
            method, url, content=b"[" * 40 + b"]" * 40, headers=json
        ).status_code,
    }
    if method == "POST" and path not in IDEMPOTENCY_EXEMPT:
        key = {"Idempotency-Key": "k" * 300}
        answers["bad Idempotency-Key"] = api.request(method, url, json={}, headers=key).status_code
    return answers


@pytest.mark.parametrize(("method", "path", "op"), OPERATIONS, ids=IDS)
def test_the_edge_answers_are_documented(
    api: Api, method: str, path: str, op: dict[str, Any]
) -> None:
    answers = _edge_answers(api, method, path)
    undocumented = {why: s for why, s in answers.items() if str(s) not in op["responses"]}
    assert not undocumented, undocumented
    assert answers["too many headers"] == 431
    if method in WRITES:
        assert answers["too large"] == 413
        assert answers["cross-origin"] == 403


def test_a_method_a_path_does_not_take_is_405_with_all_it_takes(api: Api) -> None:
    for path, item in SPEC["paths"].items():
        takes = {m.upper() for m in item}
        url = _url(path)
        for method in ("OPTIONS", "PUT", "TRACE", *({"GET", "POST", "DELETE"} - takes)):
            if method in takes:
                continue
            r = api.request(method, url)
            assert r.status_code == 405, (method, path, r.status_code)
            allow = {m.strip() for m in r.headers["allow"].split(",")}
            assert allow == takes, (method, path, allow)
            assert r.headers["content-type"].startswith("application/problem+json")
