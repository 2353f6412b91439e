"""Numbers and booleans are what JSON says (issue 22): pydantic's lax mode took ``"1"`` and
``true`` for the number 1 (a jog of ``["1", 0, 0]`` moved the robot 1 mm), ``2.0`` for the
whole number 2, and a query's ``limit=1.0``, ``+1`` or ``1_0`` for a page size.

The cases are generated from the app itself: every route's JSON body model, walked field by
field (nested models, tuples, lists, unions), and every integer or boolean parameter of its
path, query and headers. A field or a parameter added later is covered without a change here.
Each wrong value must be a 422 validation problem that names the field.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal, Union
from urllib.parse import quote

import pytest
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, RouteContext, iter_route_contexts
from kits.api_testkit import (
    NEAR_POSE,
    Api,
    assert_problem,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)
from pydantic import BaseModel

from server.api import schemas
from server.api.app import create_app
from server.api.body_check import body_kind
from server.api.deps import BULK_PER_TOKEN

Kind = Literal["real", "whole", "bool"]
Loc = tuple[str | int, ...]

#: What each kind of field must refuse (JSON values).
WRONG_JSON: dict[Kind, tuple[object, ...]] = {
    "real": ("1", True),
    "whole": ("2", True, 2.0),
    "bool": ("true", 1),
}
#: What each kind of parameter must refuse (its text).
WRONG_TEXT: dict[Kind, tuple[str, ...]] = {
    "whole": ("1.0", "1.5", "true", " 1", "+1", "1_0", "1e2"),
    "bool": ("1", "yes", "on", "True"),
}


def leaves(annotation: Any, loc: Loc = ()) -> Iterator[tuple[Loc, Kind]]:
    """Where ``annotation`` holds a number or a boolean, and which."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        yield from leaves(args[0], loc)
    elif origin in (Union, types.UnionType):
        for arg in args:
            yield from leaves(arg, loc)
    elif origin is tuple:
        items = [args[0]] if len(args) == 2 and args[1] is Ellipsis else list(args)
        for i, arg in enumerate(items):
            yield from leaves(arg, (*loc, i))
    elif origin is list:
        yield from leaves(args[0], (*loc, 0))
    elif annotation is bool:
        yield loc, "bool"
    elif annotation is int:
        yield loc, "whole"
    elif annotation is float:
        yield loc, "real"
    elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
        for name, field in annotation.model_fields.items():
            yield from leaves(field.annotation, (*loc, field.alias or name))


def models_in(annotation: Any) -> Iterator[type[BaseModel]]:
    """Every pydantic model ``annotation`` holds, nested ones included."""
    for arg in (annotation, *typing.get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            yield arg
            for field in arg.model_fields.values():
                yield from models_in(field.annotation)
        elif arg is not annotation:
            yield from models_in(arg)


def nest(loc: Loc, value: object) -> object:
    """A JSON value holding ``value`` at ``loc`` (list entries before it null)."""
    if not loc:
        return value
    head, rest = loc[0], loc[1:]
    if isinstance(head, int):
        return [None] * head + [nest(rest, value)]
    return {head: nest(rest, value)}


APP = create_app(make_settings(Path("unused")))
#: Every route, with its router's prefix (FastAPI includes a router's routes lazily).
ROUTES = [c for c in iter_route_contexts(APP.routes) if isinstance(c.original_route, APIRoute)]


def _url(route: RouteContext, **given: str) -> str:
    url = route.path
    for name in route.param_convertors:
        url = url.replace("{" + name + "}", given.get(name, "fly" if name == "name" else "1"))
    return url


def _body_cases() -> Iterator[Any]:
    for route in ROUTES:
        if route.body_field is None or body_kind(route) != "json":  # type: ignore[arg-type]
            continue
        model = route.body_field.field_info.annotation
        method = next(iter(route.methods))
        for loc, kind in sorted(set(leaves(model)), key=str):
            for value in WRONG_JSON[kind]:
                name = ".".join(map(str, loc))
                yield pytest.param(
                    method, _url(route), loc, value, id=f"{method} {route.path} {name}={value!r}"
                )


def _params(dependant: Dependant) -> Iterator[tuple[str, Any]]:
    for where, fields in (
        ("path", dependant.path_params),
        ("query", dependant.query_params),
        ("header", dependant.header_params),
    ):
        for field in fields:
            yield where, field
    for sub in dependant.dependencies:
        yield from _params(sub)


def _param_cases() -> Iterator[Any]:
    seen: set[tuple[str, str, str]] = set()
    for route in ROUTES:
        method = next(iter(route.methods))
        for where, field in _params(route.dependant):
            kinds = {kind for loc, kind in leaves(field.field_info.annotation) if loc == ()}
            if not kinds or (route.path, where, field.alias) in seen:
                continue
            seen.add((route.path, where, field.alias))
            (kind,) = kinds
            for text in WRONG_TEXT[kind]:
                yield pytest.param(
                    method,
                    route,
                    where,
                    field.alias,
                    text,
                    id=f"{method} {route.path} {where}.{field.alias}={text!r}",
                )


BODY_CASES = list(_body_cases())
PARAM_CASES = list(_param_cases())


def test_the_walk_finds_every_request_model_and_parameter() -> None:
    """The generated cases reach every request model (a ``schemas.Request`` subclass) and the
    parameters a reader would expect; an empty walk would pass every test below."""
    reached = {
        m
        for r in ROUTES
        if r.body_field is not None
        for m in models_in(r.body_field.field_info.annotation)
    }
    requests = set()
    todo = [schemas.Request]
    while todo:
        cls = todo.pop()
        requests.add(cls)
        todo.extend(cls.__subclasses__())
    requests.discard(schemas.Request)
    assert requests and requests <= reached, sorted(c.__name__ for c in requests - reached)
    names = {c.__name__ for c in reached}
    assert {"SegmentationParams", "Change", "Scale", "AdaptiveGainIn"} <= names, names
    bodies = {p.values[2] for p in BODY_CASES}
    for loc in [("translation_mm", 0), ("lambda_t",), ("lambda_t", "lambda_0"), ("k_converged",)]:
        assert loc in bodies, loc
    assert ("change", 0, "scale", "pct", 2) in bodies
    assert ("segmentation_params", "adaptive_threshold") in bodies
    params = {(p.values[2], p.values[3]) for p in PARAM_CASES}
    expected = {("query", "limit"), ("query", "offset"), ("query", "index")}
    expected |= {("path", "patient_id"), ("header", "Last-Event-ID")}
    expected.add(("query", "include_revoked"))
    assert expected <= params, expected - params


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """A sample with a reference and an ended job, ids 1: a route whose ids exist gets as far
    as its parameters' validation (the event stream looks its job up first)."""
    with running_app(make_settings(tmp_path_factory.mktemp("strict"))) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        r = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/reposition",
            role="lims",
            json={"acquire_followup": False},
        )
        assert r.status_code == 202, r.text
        follow_events(api, r.json()["id"])
        yield api


def _names_field(body: dict[str, Any], field: str) -> bool:
    return any(e["field"] == field for e in body.get("errors", []))


@pytest.mark.parametrize(("method", "url", "loc", "value"), BODY_CASES)
def test_a_body_number_or_boolean_refuses_another_type(
    api: Api, method: str, url: str, loc: Loc, value: object
) -> None:
    r = api.request(method, url, role="admin", json=nest(loc, value))
    body = assert_problem(r, 422)
    field = ".".join(map(str, ("body", *loc)))
    assert body["type"].endswith(":validation"), body
    assert _names_field(body, field), (field, body["errors"])


@pytest.mark.parametrize(("method", "route", "where", "name", "text"), PARAM_CASES)
def test_a_parameter_refuses_text_that_is_not_its_type(
    api: Api, method: str, route: RouteContext, where: str, name: str, text: str
) -> None:
    kw: dict[str, Any] = {}
    if where == "path":
        url = _url(route, **{name: quote(text, safe="")})
    else:
        url = _url(route)
        kw = {"params": {name: text}} if where == "query" else {"headers": {name: text}}
    if method in ("POST", "PUT", "PATCH", "DELETE"):
        kw["json"] = {}
    r = api.request(method, url, role="admin", **kw)
    body = assert_problem(r, 422)
    assert _names_field(body, f"{where}.{name}"), body


def test_the_words_say_a_string_is_no_number(api: Api) -> None:
    before = api.get("/api/v1/devices", role="viewer").json()["robot"]["q"]
    r = api.post("/api/v1/robot/jog", role="operator", json={"translation_mm": ["1", 0, 0]})
    body = assert_problem(r, 422)
    assert 'must be a number (mm), got the string "1"' in body["detail"], body
    assert api.get("/api/v1/devices", role="viewer").json()["robot"]["q"] == before
    r = api.get("/api/v1/jobs/1/events", role="viewer", headers={"Last-Event-ID": "1.0"})
    assert (
        "header.Last-Event-ID: must be a whole number, got 1.0" in assert_problem(r, 422)["detail"]
    )


def test_a_refused_download_gives_its_slot_back(api: Api) -> None:
    """The download slot is taken before the id is validated: a refused id kept it (two of
    them and the token could download nothing: 429 for ever)."""
    for _ in range(3 * BULK_PER_TOKEN):
        assert_problem(api.get("/api/v1/biopsies/true/volume", role="viewer"), 422)
        assert_problem(api.get("/api/v1/biopsies/1.0/cloud.ply", role="viewer"), 422)
    assert api.ctx.bulk.in_progress == 0
    r = api.get("/api/v1/biopsies/1/cloud.ply", role="viewer")
    assert r.status_code == 200, r.text
    assert api.ctx.bulk.in_progress == 0


def test_a_parameter_given_twice_is_refused(api: Api) -> None:
    """No parameter is a list: FastAPI kept the last of two silently."""
    r = api.get("/api/v1/patients?external_id=PAT-0001&external_id=PAT-0002", role="lims")
    body = assert_problem(r, 422)
    assert [e["field"] for e in body["errors"]] == ["query.external_id"], body
    r = api.get("/api/v1/biopsies/1/slices?axis=x&axis=y", role="viewer")
    assert [e["field"] for e in assert_problem(r, 422)["errors"]] == ["query.axis"]
    assert api.get("/api/v1/patients?external_id=PAT-0001", role="lims").json()["total"] == 1
