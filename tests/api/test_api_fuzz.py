"""Property-based fuzzing of the whole API from its OpenAPI document (schemathesis): no
request, valid or not, makes the server answer 5xx, and every answer is one the document
states (issue 22): its status documented for the operation, its media type and headers the
documented ones, its body the documented schema; a request the document allows is not
refused by the request's validation (a rule enforced and not stated in the schema), and one
it refuses is refused (a rule stated and not enforced: "1" where a number is meant).

The default run is small (a few examples per operation, with an operator token, an admin's
for the admin routes, on a quarter-preset app); ``pytest -m slow`` runs a longer one with
schemathesis's boundary-value phase, which also sends the methods a path does not take (a
405 with the path's whole ``Allow``). The event stream is left out: it stays open while a
fuzzed job runs (it has its own tests).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from kits.api_testkit import issue_tokens, make_settings
from schemathesis.checks import not_a_server_error
from schemathesis.python import asgi
from schemathesis.specs.openapi import checks as openapi_checks

from server.api.app import create_app


def schema_valid_requests_pass_validation(ctx: Any, response: Any, case: Any) -> None:
    """A request generated from the document (positive mode) is never a 400 or a 422
    ``validation`` problem for one field: that field's rule is enforced and not stated.
    Excepted: a 422 of the state (an unknown sample, a move outside the workspace: other
    kinds), a model's cross-field rule (its error names an object, not a field: JSON Schema
    cannot compare two fields; the model's description states it), and a whole number sent
    as 34.0 (JSON Schema's integer is any number without a fraction's value; this API takes
    a whole number written as one, and its description says so)."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive:
        return
    if response.status_code not in (400, 422):
        return
    problem = response.json()
    if response.status_code == 422 and not problem.get("type", "").endswith(":validation"):
        return
    fields = [
        e
        for e in problem.get("errors") or [{"field": "request", "type": "?"}]
        if e["type"] != "int_type"
        and (e["type"] != "value_error" or not _names_an_object(case, e["field"]))
    ]
    if response.status_code == 400 or fields:
        raise AssertionError(
            f"a request the document allows was refused ({response.status_code}): "
            f"{problem.get('detail')} (errors: {fields})"
        )


def _names_an_object(case: Any, field: str) -> bool:
    """Whether ``field`` (``body.change.0``) is an object of the request body's schema."""
    parts = field.split(".")
    if parts[0] != "body":
        return False
    spec = case.operation.schema.raw_schema
    content = case.operation.definition.raw.get("requestBody", {}).get("content", {})
    node = next(iter(content.values()), {}).get("schema", {})
    for part in parts[1:]:
        node = _object_branch(spec, node)
        if part.isdigit():
            items = node.get("prefixItems")
            node = items[int(part)] if items else node.get("items", {})
        else:
            node = node.get("properties", {}).get(part, {})
    return "properties" in _object_branch(spec, node)


def _object_branch(spec: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = spec["components"]["schemas"][node["$ref"].rsplit("/", 1)[-1]]
    for branch in node.get("anyOf", []):
        branch = _object_branch(spec, branch)
        if "properties" in branch or "items" in branch or "prefixItems" in branch:
            return branch
    return node


FUZZ_CHECKS = [
    not_a_server_error,
    openapi_checks.status_code_conformance,
    openapi_checks.content_type_conformance,
    openapi_checks.response_headers_conformance,
    openapi_checks.response_schema_conformance,
    openapi_checks.negative_data_rejection,  # what the document refuses, the server refuses
    openapi_checks.missing_required_header,
    openapi_checks.allow_header_conformance,
    openapi_checks.unsupported_method,
    schema_valid_requests_pass_validation,
]
_HEALTH = list(HealthCheck)
#: Routes an operator may not call, fuzzed with an admin's token (the calibration's POST
#: stays an operator's 403: a fuzzed run would move the rig for a minute).
_ADMIN_PREFIXES = ("/api/v1/tokens", "/api/v1/audit")


# The schema comes from an app that never starts (no lifespan, no files); the requests go to
# the module's app, which schemathesis starts on its first call.
_SPEC = create_app(make_settings(Path("unused"))).openapi()
#: The default run: generated examples only (no boundary-value "coverage" phase, which alone
#: takes ~10 s here); the slow run adds it.
quick = schemathesis.openapi.from_dict(
    _SPEC, config=schemathesis.Config.from_dict({"phases": {"coverage": {"enabled": False}}})
).exclude(path_regex=r"/events$")
thorough = schemathesis.openapi.from_dict(_SPEC).exclude(path_regex=r"/events$")


@pytest.fixture(scope="module")
def fuzz_target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    app_settings = make_settings(tmp_path_factory.mktemp("fuzz"))
    tokens = issue_tokens(app_settings)
    yield {"app": create_app(app_settings), "tokens": tokens}
    asgi.shutdown_lifespans()  # stops a fuzzed job cleanly, closes the store


def _negates_the_token(case: Any) -> bool:
    """Whether schemathesis meant this request to go without its token (a negative case of
    the bearer scheme): it is sent as generated then, not with the fixture's token."""
    meta = case.meta
    if meta is None or meta.generation.mode.is_positive:
        return False
    data = meta.phase.data
    names = {getattr(data, "parameter", None)}
    names |= {getattr(m, "parameter", None) for m in getattr(data, "mutations", None) or ()}
    return "Authorization" in names


def _call(case: Any, fuzz_target: dict[str, Any]) -> None:
    admin = case.path.startswith(_ADMIN_PREFIXES) or (
        case.path == "/api/v1/admin/calibration" and case.method == "GET"
    )
    token = fuzz_target["tokens"]["admin" if admin else "operator"]
    headers = {} if _negates_the_token(case) else {"Authorization": f"Bearer {token}"}
    response = case.call(app=fuzz_target["app"], headers=headers)
    case.validate_response(response, checks=FUZZ_CHECKS)
    if response.status_code >= 400:
        assert response.headers["content-type"][0].startswith("application/problem+json")


@quick.parametrize()
@settings(max_examples=12, deadline=None, suppress_health_check=_HEALTH, database=None)
def test_fuzz_answers_as_documented(case: Any, fuzz_target: dict[str, Any]) -> None:
    _call(case, fuzz_target)


@pytest.mark.slow
@thorough.parametrize()
@settings(max_examples=100, deadline=None, suppress_health_check=_HEALTH, database=None)
def test_fuzz_answers_as_documented_long(case: Any, fuzz_target: dict[str, Any]) -> None:
    _call(case, fuzz_target)
