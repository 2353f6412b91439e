"""Bad input gets a 4xx RFC 9457 problem that says what to fix; an unexpected error a bare
500 problem. Unknown ids, malformed JSON, wrong units or ranges, NaN, huge bodies."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
from kits.api_testkit import Api, assert_problem, make_settings, register_and_acquire, running_app


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("errors"))) as api:
        api.ids = register_and_acquire(api)  # type: ignore[attr-defined]
        yield api


@pytest.mark.parametrize(
    "path",
    [
        "/api/v1/patients/4242",
        "/api/v1/samples/4242",
        "/api/v1/biopsies/4242",
        "/api/v1/biopsies/4242/volume",
        "/api/v1/biopsies/4242/comparison",
        "/api/v1/jobs/4242",
        "/api/v1/jobs/4242/trace",
        "/api/v1/jobs/4242/events",
        "/api/v1/no/such/route",
    ],
)
def test_unknown_ids_are_404_problems(api: Api, path: str) -> None:
    problem = assert_problem(api.get(path), 404)
    assert problem["instance"] == path
    assert "4242" in problem["detail"] or "no resource" in problem["detail"]


def test_unknown_id_on_a_write_is_a_404(api: Api) -> None:
    assert_problem(api.post("/api/v1/biopsies/4242/reposition", role="lims", json={}), 404)
    assert_problem(
        api.post("/api/v1/patients/4242/samples", role="lims", json={"label": "a", "kind": "b"}),
        404,
    )


@pytest.mark.parametrize("bad_id", ["0", "-3", "abc", str(2**70)])
def test_malformed_ids_are_422(api: Api, bad_id: str) -> None:
    problem = assert_problem(api.get(f"/api/v1/jobs/{bad_id}"), 422)
    assert problem["errors"][0]["field"] == "path.job_id"


def test_wrong_method_is_a_405_problem(api: Api) -> None:
    assert_problem(api.request("PUT", "/api/v1/patients"), 405)


def test_malformed_json_is_a_400_problem(api: Api) -> None:
    r = api.post(
        "/api/v1/patients",
        role="lims",
        content=b'{"external_id": ',
        headers={"Content-Type": "application/json"},
    )
    problem = assert_problem(r, 400)
    assert "JSON" in problem["detail"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_are_refused(api: Api, literal: str) -> None:
    body = f'{{"translation_mm": [{literal}, 4, 1], "rotation_deg": [0, 0, 0]}}'
    r = api.post(
        "/api/v1/sim/placement",
        role="operator",
        content=body.encode(),
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code in (400, 422)
    assert_problem(r, r.status_code)
    r = api.post(
        f"/api/v1/biopsies/{api.ids['biopsy']}/reposition",  # type: ignore[attr-defined]
        role="lims",
        content=f'{{"lambda_t": {literal}}}'.encode(),
        headers={"Content-Type": "application/json"},
    )
    assert_problem(r, r.status_code)
    assert r.status_code in (400, 422)
    assert api.get("/api/v1/jobs").json()["total"] == 0


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"lambda_t": 0}, "body.lambda_t"),
        ({"lambda_t": -3}, "body.lambda_t"),
        ({"lambda_r": "fast"}, "body.lambda_r"),
        ({"max_iterations": 0}, "body.max_iterations"),
        ({"max_iterations": 1001}, "body.max_iterations"),
        ({"tol_t_mm": 0}, "body.tol_t_mm"),
        ({"tol_r_deg": -0.1}, "body.tol_r_deg"),
        ({"control_step_s": 0}, "body.control_step_s"),
        ({"method": "magic"}, "body.method"),
        ({"tol_t": 0.002}, "body.tol_t"),  # unit missing from the name: unknown field
        ({"lambda_t": {"lambda_0": 1, "lambda_inf": 2, "lambda_dot_0": 1}}, "body"),
    ],
)
def test_reposition_ranges_are_validated(api: Api, body: dict, field: str) -> None:
    bid = api.ids["biopsy"]  # type: ignore[attr-defined]
    r = api.post(f"/api/v1/biopsies/{bid}/reposition", role="lims", json=body)
    problem = assert_problem(r, 422)
    fields = [e["field"] for e in problem["errors"]]
    assert any(f.startswith(field) for f in fields), fields
    assert problem["type"].endswith("validation")


def test_an_unstable_control_step_is_refused(api: Api) -> None:
    """λΔt ≥ 2 makes the discrete loop unstable (SPEC §3); it is refused as any λΔt beyond
    the rig's bound (1.8 for its 2° calibration error bound) is, not with a bare 2."""
    bid = api.ids["biopsy"]  # type: ignore[attr-defined]
    r = api.post(
        f"/api/v1/biopsies/{bid}/reposition",
        role="lims",
        json={"lambda_t": 3.0, "control_step_s": 0.7},
    )
    problem = assert_problem(r, 422)
    assert problem["type"].endswith("unstable-gains")
    assert "1.8" in problem["detail"]
    ok = {"lambda_t": 3.0, "lambda_r": 0.52, "control_step_s": 0.5, "max_iterations": 1}
    r = api.post(f"/api/v1/biopsies/{bid}/reposition", role="lims", json=ok)
    assert r.status_code == 202
    assert r.json()["params"]["control_step_s"] == 0.5
    api.ctx.runner.wait(r.json()["id"], 30)


@pytest.mark.parametrize(
    "body",
    [
        {"translation": [4, 4, 1], "rotation": [0, 0, 0]},  # no units in the names
        {"translation_mm": [4, 4], "rotation_deg": [0, 0, 0]},
        {"translation_mm": [4, 4, 1]},
        {"translation_mm": [4, 4, 1], "rotation_deg": [0, 0, 0], "random": True},
        {"translation_mm": [4, 4, 1000], "rotation_deg": [0, 0, 0]},
        {"translation_mm": [4, 4, 1], "rotation_deg": [0, 0, 400]},
        {"random": True, "seed": -1},
        {"random": True, "sample": "unicorn"},
        {"random": "yes"},  # a JSON boolean, not a word that reads as one
        {"random": True, "new_session": 1},
        {"translation_mm": [0.1, 0.1, 1], "rotation_deg": [0, 0, 0]},  # out of the FOV
        {},
    ],
)
def test_bad_placements_are_422(api: Api, body: dict) -> None:
    before = api.ctx.rig.sim.true_T_oct_sample()
    assert_problem(api.post("/api/v1/sim/placement", role="operator", json=body), 422)
    assert (api.ctx.rig.sim.true_T_oct_sample() == before).all()  # nothing moved


def test_patient_and_sample_fields_are_validated(api: Api) -> None:
    for body in ({}, {"external_id": ""}, {"external_id": "has space"}, {"external_id": 7}):
        assert_problem(api.post("/api/v1/patients", role="lims", json=body), 422)
    assert_problem(api.post("/api/v1/patients", role="lims", json={"external_id": "PAT-0001"}), 409)
    pid = api.ids["patient"]  # type: ignore[attr-defined]
    for body in (
        {"label": "x"},
        {"label": "x", "kind": "y", "segmentation_params": {"threshold": -5}},
        {"label": "x", "kind": "y", "segmentation_params": {"median_window_px": 2}},
        {"label": "x", "kind": "y", "segmentation_params": {"no_such_param": 1}},
    ):
        assert_problem(api.post(f"/api/v1/patients/{pid}/samples", role="lims", json=body), 422)


def test_huge_bodies_are_413_and_huge_arrays_422(api: Api) -> None:
    huge = json.dumps({"translation_mm": [1.0] * 400_000, "rotation_deg": [0, 0, 0]})
    assert len(huge) > api.ctx.settings.max_json_bytes
    r = api.post(
        "/api/v1/sim/placement",
        role="operator",
        content=huge.encode(),
        headers={"Content-Type": "application/json"},
    )
    assert_problem(r, 413)
    long = {"translation_mm": [1.0] * 50_000, "rotation_deg": [0, 0, 0]}
    problem = assert_problem(api.post("/api/v1/sim/placement", role="operator", json=long), 422)
    assert len(problem["errors"]) < 10  # a summary, not an echo of the input
    assert len(json.dumps(problem)) < 5000


def test_pagination_limits(api: Api) -> None:
    assert_problem(api.get("/api/v1/patients?limit=0", role="lims"), 422)
    assert_problem(api.get("/api/v1/patients?limit=5000", role="lims"), 422)
    assert_problem(api.get("/api/v1/patients?offset=-1", role="lims"), 422)


def test_an_unexpected_error_is_a_bare_500_problem(
    api: Api, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def broken() -> None:
        raise RuntimeError("secret internals: /etc/passwd")

    monkeypatch.setattr(api.ctx.rig.hexapod, "q", broken)
    r = api.get("/api/v1/devices", role="viewer")
    problem = assert_problem(r, 500)
    assert "secret internals" not in r.text
    assert "RuntimeError" not in r.text
    assert "logged" in problem["detail"]
    assert "secret internals" in caplog.text  # for the administrator, in the log


def test_openapi_documents_problems(api: Api) -> None:
    doc = api.get("/openapi.json", role=None).json()
    op = doc["paths"]["/api/v1/patients"]["post"]
    assert set(op["responses"]["422"]["content"]) == {"application/problem+json"}
    assert "Problem" in doc["components"]["schemas"]
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    docs = api.get("/docs", role=None)
    assert docs.status_code == 200
    assert "/vendor/swagger-ui/swagger-ui-bundle.js" in docs.text
    assert "cdn" not in docs.text.lower()
    assert api.get("/vendor/swagger-ui/swagger-ui-bundle.js", role=None).status_code == 200
    assert api.get("/redoc", role=None).status_code == 404


def test_simulator_routes_are_404_on_real_devices(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(api.ctx.rig, "sim", None)  # as a rig of real drivers has
    body = {"random": True, "seed": 3}
    problem = assert_problem(api.post("/api/v1/sim/placement", role="operator", json=body), 404)
    assert "real devices" in problem["detail"]
    assert_problem(api.get("/api/v1/sim/meshes", role="viewer"), 404)
    assert api.get("/api/v1/devices").json()["sample"] is None
