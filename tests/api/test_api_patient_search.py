"""Finding patients (new-user audit, point 6): ``q`` searches the LIMS ids, ignoring case,
while ``external_id`` stays the exact lookup a LIMS makes before registering; a list route
refuses a query parameter it does not take (a 422 problem naming it) instead of answering
every row unfiltered."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from kits.api_testkit import Api, assert_problem, make_settings, running_app

IDS = ("PAT-A1", "pat-0a12", "PAT-B2", "PAT_%X")


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("search"))) as api:
        for external_id in IDS:
            r = api.post("/api/v1/patients", role="lims", json={"external_id": external_id})
            assert r.status_code == 201, r.text
        yield api


def ids_of(api: Api, query: str) -> list[str]:
    r = api.get(f"/api/v1/patients?{query}", role="lims")
    assert r.status_code == 200, r.text
    return [p["external_id"] for p in r.json()["items"]]


def test_q_searches_the_ids_ignoring_case(api: Api) -> None:
    assert ids_of(api, "q=A1") == ["pat-0a12", "PAT-A1"]  # newest first
    assert ids_of(api, "q=a1") == ["pat-0a12", "PAT-A1"]
    assert ids_of(api, "q=b2&limit=10") == ["PAT-B2"]
    assert ids_of(api, "q=zz") == []
    # % and _ are letters of an id, not wildcards.
    assert ids_of(api, "q=_") == ["PAT_%X"] and ids_of(api, "q=%25") == ["PAT_%X"]
    assert_problem(api.get("/api/v1/patients?q=", role="lims"), 422)


def test_external_id_stays_exact(api: Api) -> None:
    assert ids_of(api, "external_id=PAT-A1") == ["PAT-A1"]
    assert ids_of(api, "external_id=pat-a1") == []
    assert ids_of(api, "external_id=PAT") == []


@pytest.mark.parametrize(
    ("path", "name"),
    [("/api/v1/patients?Q=A1", "Q"), ("/api/v1/patients?search=A1", "search"),
     ("/api/v1/jobs?stat=running", "stat"), ("/api/v1/patients/1/samples?role=x", "role")],
)  # fmt: skip
def test_a_list_refuses_a_parameter_it_does_not_take(api: Api, path: str, name: str) -> None:
    body = assert_problem(api.get(path, role="lims"), 422)
    assert f"'{name}'" in body["detail"] and "this route takes" in body["detail"]
    assert [e["field"] for e in body["errors"]] == [f"query.{name}"]
    assert body["type"].endswith(":validation")


def test_q_is_in_the_document(api: Api) -> None:
    spec = api.client.get("/openapi.json").json()
    params = {p["name"]: p for p in spec["paths"]["/api/v1/patients"]["get"]["parameters"]}
    assert "ignoring case" in params["q"]["description"]
    assert "exactly" in params["external_id"]["description"]


def test_routes_that_are_not_lists_are_unchanged(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path / "d")) as api:
        assert api.get("/api/v1/devices?anything=1", role="viewer").status_code == 200
