"""The API's contract as an integrator reads it (issue 12, point 7): readable operation ids and
tags, the headers the middleware handles declared, binary responses with their schema, one list
order, follow-ups as an explicit request, the segmentation parameters behind their own route,
one point count per biopsy, and bodies checked at the edge on every route that takes one (or
none)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from kits.api_testkit import (
    NEAR_POSE,
    REFERENCE_POSE,
    Api,
    assert_problem,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.api.app import create_app
from server.api.body_check import UNCHECKED
from server.api.middleware import IDEMPOTENCY_EXEMPT
from server.api.openapi_doc import TAGS

SPEC = create_app(make_settings(Path("unused"))).openapi()
OPERATIONS = [
    (path, method, op)
    for path, item in SPEC["paths"].items()
    for method, op in item.items()
    if method in ("get", "post", "put", "patch", "delete")
]
SNAKE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")
GARBAGE = b"\xff\xfe\x00"


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("contract"))) as api:
        yield api


# -- the document --------------------------------------------------------------------------


def test_operation_ids_are_unique_readable_snake_case() -> None:
    ids = [op["operationId"] for _, _, op in OPERATIONS]
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)
    for path, method, op in OPERATIONS:
        oid = op["operationId"]
        assert SNAKE.match(oid), (method, path, oid)
        # FastAPI's default glues the path and the method on: create_patient_api_v1_patients_post
        assert "api_v1" not in oid and not oid.endswith(f"_{method}"), (method, path, oid)
    by_id = {op["operationId"]: (method, path) for path, method, op in OPERATIONS}
    assert by_id["create_patient"] == ("post", "/api/v1/patients")
    assert by_id["list_jobs"] == ("get", "/api/v1/jobs")
    assert by_id["download_biopsy_volume"] == ("get", "/api/v1/biopsies/{biopsy_id}/volume")


def test_every_operation_has_one_resource_tag() -> None:
    names = {t["name"] for t in TAGS}
    assert [t["name"] for t in SPEC["tags"]] == [t["name"] for t in TAGS]
    for path, method, op in OPERATIONS:
        assert len(op["tags"]) == 1 and op["tags"][0] in names, (method, path, op["tags"])


def test_headers_are_declared() -> None:
    for path, method, op in OPERATIONS:
        headers = {p["name"] for p in op.get("parameters", []) if p["in"] == "header"}
        honoured = method == "post" and path not in IDEMPOTENCY_EXEMPT
        assert ("Idempotency-Key" in headers) == honoured, (method, path)
        for code, response in op["responses"].items():
            declared = response.get("headers", {})
            if code in ("201", "202"):
                assert "Location" in declared, (method, path, code)
            if code in ("409", "429", "503"):
                assert "Retry-After" in declared, (method, path, code)
    events = SPEC["paths"]["/api/v1/jobs/{job_id}/events"]["get"]
    assert "Last-Event-ID" in {p["name"] for p in events["parameters"]}


@pytest.mark.parametrize(
    ("path", "media_type"),
    [
        ("/api/v1/biopsies/{biopsy_id}/volume", "application/zip"),
        ("/api/v1/biopsies/{biopsy_id}/slices", "image/png"),
        ("/api/v1/biopsies/{biopsy_id}/cloud.ply", "application/octet-stream"),
    ],
)
def test_binary_responses_have_a_schema(path: str, media_type: str) -> None:
    content = SPEC["paths"][path]["get"]["responses"]["200"]["content"]
    assert next(iter(content)) == media_type  # the real type first, for a reader
    for media in content.values():
        assert media["schema"] == {"type": "string", "format": "binary"}
    assert "application/octet-stream" in content  # the one a generator knows


def test_text_responses_have_a_schema() -> None:
    events = SPEC["paths"]["/api/v1/jobs/{job_id}/events"]["get"]["responses"]["200"]
    assert events["content"]["text/event-stream"]["schema"] == {"type": "string"}


def test_list_routes_say_newest_first_and_page_alike() -> None:
    lists = [
        (path, op)
        for path, method, op in OPERATIONS
        if method == "get"
        and "Page_" in str(op["responses"]["200"].get("content", {}).get("application/json"))
    ]
    assert len(lists) >= 6, [p for p, _ in lists]
    for path, op in lists:
        assert "newest first" in op["description"], path
        params = {p["name"]: p for p in op["parameters"] if p["in"] == "query"}
        assert params["offset"]["schema"]["minimum"] == 0, path
        assert params["limit"]["schema"]["maximum"] == 1000, path


def test_samples_keep_segmentation_parameters_apart() -> None:
    sample = SPEC["components"]["schemas"]["Sample"]
    assert "segmentation_params" not in sample["properties"]
    biopsy = SPEC["components"]["schemas"]["Biopsy"]
    assert "n_points" in biopsy["properties"]
    quality = SPEC["components"]["schemas"]["BiopsyQuality"]
    assert "n_points" not in quality["properties"] and "n_pca_points" in quality["properties"]
    reposition = SPEC["components"]["schemas"]["RepositionRequest"]
    assert reposition["properties"]["acquire_followup"]["default"] is True


# -- bodies at the edge --------------------------------------------------------------------


def _concrete(path: str) -> str:
    return re.sub(r"\{name\}", "fly", re.sub(r"\{\w+_id\}", "1", path))


WRITES = [
    (path, method, op)
    for path, method, op in OPERATIONS
    if method in ("post", "put", "patch", "delete")
    and "multipart/form-data" not in op.get("requestBody", {}).get("content", {})
    and path not in UNCHECKED
]


@pytest.fixture(scope="module")
def one_of_each(api: Api) -> dict[str, int]:
    """Ids 1 exist (a patient, a sample): a body that got through would be acted on."""
    r = api.post("/api/v1/patients", role="lims", json={"external_id": "PAT-EDGE"})
    patient = r.json()["id"]
    r = api.post(
        f"/api/v1/patients/{patient}/samples", role="lims", json={"label": "a", "kind": "b"}
    )
    assert (patient, r.json()["id"]) == (1, 1)
    return {"patient": patient, "sample": 1}


@pytest.mark.parametrize(("path", "method", "op"), WRITES, ids=[f"{m} {p}" for p, m, _ in WRITES])
def test_garbage_bodies_are_refused_on_every_write(
    api: Api, one_of_each: dict[str, int], path: str, method: str, op: dict[str, Any]
) -> None:
    url = _concrete(path)
    cases = [
        ({"Content-Type": "application/json"}, GARBAGE, 400),
        ({}, GARBAGE, 400),  # no Content-Type: parsed as JSON, as FastAPI does
        ({"Content-Type": "text/plain"}, GARBAGE, 415),
        ({"Content-Type": "application/x-www-form-urlencoded"}, b"a=1", 415),
        ({"Content-Type": "application/json"}, "{}".encode("utf-16"), 400),
        ({"Content-Type": "application/json"}, b"[1, 2]", 422),  # the wrong type
    ]
    for headers, body, status in cases:
        r = api.request(method.upper(), url, role="admin", content=body, headers=headers)
        assert_problem(r, status)
    # Nothing was acted on: the sample still has no biopsy.
    biopsies = api.get(f"/api/v1/samples/{one_of_each['sample']}/biopsies", role="viewer")
    assert biopsies.json()["total"] == 0


def test_the_emergency_stop_acts_whatever_its_body(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        r = api.post("/api/v1/robot/stop", role="operator", content=GARBAGE)
        assert r.status_code == 200, r.text
        assert api.get("/api/v1/devices", role="viewer").json()["hexapod"]["fault"]


def test_a_route_without_a_body_takes_none_or_an_empty_object(api: Api) -> None:
    assert api.post("/api/v1/robot/clear-fault", role="operator").status_code == 200
    assert api.post("/api/v1/robot/clear-fault", role="operator", json={}).status_code == 200
    r = api.post("/api/v1/robot/clear-fault", role="operator", json={"force": True})
    assert assert_problem(r, 422)["type"].endswith(":unexpected-body")


# -- behaviour -----------------------------------------------------------------------------


def test_lists_are_newest_first(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        p2 = api.post("/api/v1/patients", role="lims", json={"external_id": "PAT-2"}).json()
        s2 = api.post(
            f"/api/v1/patients/{ids['patient']}/samples",
            role="lims",
            json={"label": "b", "kind": "insect"},
        ).json()
        place(api, REFERENCE_POSE)
        b2 = api.post(f"/api/v1/samples/{ids['sample']}/biopsies", role="operator").json()

        def listed(path: str, role: str = "admin") -> list[int]:
            return [x["id"] for x in api.get(path, role=role).json()["items"]]

        assert listed("/api/v1/patients") == [p2["id"], ids["patient"]]
        assert listed(f"/api/v1/patients/{ids['patient']}/samples") == [s2["id"], ids["sample"]]
        assert listed(f"/api/v1/samples/{ids['sample']}/biopsies") == [b2["id"], ids["biopsy"]]
        tokens = listed("/api/v1/tokens")
        assert tokens == sorted(tokens, reverse=True)
        page = api.get("/api/v1/patients?offset=1&limit=1", role="lims").json()
        assert [p["id"] for p in page["items"]] == [ids["patient"]] and page["total"] == 2


def test_a_followup_is_an_explicit_request(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        ref = api.get(f"/api/v1/biopsies/{ids['biopsy']}", role="viewer").json()
        # One point count: the stored cloud's; the PCA's named for what it counts.
        assert "n_points" not in ref["quality"]
        assert 0 < ref["quality"]["n_pca_points"] <= ref["n_points"]
        assert ref["pose_method"] == "pca"
        sample = api.get(f"/api/v1/samples/{ids['sample']}", role="lims").json()
        assert "segmentation_params" not in sample
        seg = api.get(f"/api/v1/samples/{ids['sample']}/segmentation", role="lims")
        assert seg.status_code == 200 and len(seg.json()) >= 10

        place(api, NEAR_POSE)
        r = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/reposition",
            role="lims",
            json={"acquire_followup": False},
        )
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        follow_events(api, job_id)
        job = api.get(f"/api/v1/jobs/{job_id}", role="viewer").json()
        assert job["state"] == "converged", job
        assert job["followup_biopsy_id"] is None
        assert job["params"]["acquire_followup"] is False

        url = f"/api/v1/samples/{ids['sample']}/biopsies"
        assert_problem(api.post(url, role="operator", json={"role": "follow-up"}), 422)
        r = api.post(url, role="operator", json={"role": "reference", "reference_biopsy_id": 1})
        assert_problem(r, 422)
        r = api.post(
            url, role="operator", json={"role": "follow-up", "reference_biopsy_id": ids["biopsy"]}
        )
        assert r.status_code == 201, r.text
        fu = r.json()
        assert r.headers["location"] == f"/api/v1/biopsies/{fu['id']}"
        assert (fu["role"], fu["reference_biopsy_id"]) == ("follow-up", ids["biopsy"])
        assert fu["pose_method"] == "pca+icp"
        cmp = api.get(f"/api/v1/biopsies/{fu['id']}/comparison", role="viewer").json()
        assert cmp["distances"]["n_points"] == fu["n_points"]
        assert cmp["residual_translation_mm"] < 0.05  # repositioned, then acquired in place
        # A follow-up is never a reference of another follow-up.
        r = api.post(
            url, role="operator", json={"role": "follow-up", "reference_biopsy_id": fu["id"]}
        )
        assert assert_problem(r, 409)["type"].endswith(":not-a-reference")


def test_rig_busy_says_when_to_retry(api: Api, one_of_each: dict[str, int]) -> None:
    rig = api.ctx.rig
    rig.try_claim("a test holding the rig")
    try:
        r = api.post(f"/api/v1/samples/{one_of_each['sample']}/biopsies", role="operator")
        body = assert_problem(r, 409)
        assert body["type"].endswith(":rig-busy")
        assert int(r.headers["retry-after"]) > 0
        assert "retry in" in body["detail"]
        r = api.post("/api/v1/robot/home", role="operator")
        assert assert_problem(r, 409)["type"].endswith(":rig-busy")
        assert "retry-after" in r.headers
    finally:
        rig.release()


def test_binary_downloads_offer_octet_stream(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        url = f"/api/v1/biopsies/{ids['biopsy']}/slices"
        r = api.get(url, role="viewer")
        assert r.headers["content-type"] == "image/png"
        r = api.get(url, role="viewer", headers={"Accept": "application/octet-stream"})
        assert r.headers["content-type"] == "application/octet-stream"
        assert r.content.startswith(b"\x89PNG")
