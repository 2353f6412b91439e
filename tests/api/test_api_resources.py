"""Idempotent POSTs, the emergency stop, sample meshes, deletion and the audit trail."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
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


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("resources"))) as api:
        yield api


def test_idempotency_key_replays_the_first_response(
    tmp_path: Path, database_url: str | None
) -> None:
    settings = make_settings(tmp_path, database_url=database_url)
    with running_app(settings) as api:
        key = {"Idempotency-Key": "lims-req-0001"}
        body = {"external_id": "PAT-IDEM"}
        first = api.post("/api/v1/patients", role="lims", json=body, headers=key)
        assert first.status_code == 201
        again = api.post("/api/v1/patients", role="lims", json=body, headers=key)
        assert again.status_code == 201
        assert again.json() == first.json()
        assert again.headers["location"] == first.headers["location"]
        assert again.headers["idempotent-replayed"] == "true"
        assert "idempotent-replayed" not in first.headers
        assert api.get("/api/v1/patients", role="lims").json()["total"] == 1
        # The same key with another body is a mistake the client must hear about.
        other = api.post(
            "/api/v1/patients", role="lims", json={"external_id": "PAT-X"}, headers=key
        )
        assert_problem(other, 422)
        # Keys belong to their token: another token's same key is another request.
        assert_problem(api.post("/api/v1/patients", role="operator", json=body, headers=key), 409)
        # A failed request is not remembered: its retry runs again (and fails again).
        dup = {"Idempotency-Key": "lims-req-0002"}
        for _ in range(2):
            r = api.post("/api/v1/patients", role="lims", json=body, headers=dup)
            assert_problem(r, 409)
            assert "idempotent-replayed" not in r.headers
        assert_problem(
            api.post("/api/v1/patients", role="lims", json=body, headers={"Idempotency-Key": ""}),
            400,
        )
        # Token creation is exempt: its response holds a secret that must not be stored.
        tk = {"Idempotency-Key": "admin-1"}
        t1 = api.post("/api/v1/tokens", json={"name": "a", "role": "viewer"}, headers=tk)
        t2 = api.post("/api/v1/tokens", json={"name": "a", "role": "viewer"}, headers=tk)
        assert t1.json()["id"] != t2.json()["id"]
        tokens = api.tokens
    # Keys outlive a restart (when a LIMS is most likely to retry).
    with running_app(settings, tokens) as api:
        again = api.post("/api/v1/patients", role="lims", json=body, headers=key)
        assert again.status_code == 201
        assert again.json() == first.json()


def test_a_retried_reposition_starts_one_job(api: Api) -> None:
    ids = register_and_acquire(api, external_id="PAT-RETRY")
    place(api, NEAR_POSE)
    key = {"Idempotency-Key": "reposition-7"}
    url = f"/api/v1/biopsies/{ids['biopsy']}/reposition"
    first = api.post(url, role="lims", json={"max_iterations": 50}, headers=key)
    retry = api.post(url, role="lims", json={"max_iterations": 50}, headers=key)
    assert first.status_code == retry.status_code == 202
    assert retry.json()["id"] == first.json()["id"]
    assert retry.headers["location"] == first.headers["location"]
    follow_events(api, first.json()["id"])
    assert api.get("/api/v1/jobs").json()["total"] == 1


def test_emergency_stop_ends_the_job_and_faults_the_robot(api: Api) -> None:
    ids = register_and_acquire(api, external_id="PAT-ESTOP")
    place(api, NEAR_POSE)
    body = {
        "strategy": "paper",
        "control_step_s": 0.01,
        "max_iterations": 1000,
        "k_diverging": 100,
    }  # slow, steady
    url = f"/api/v1/biopsies/{ids['biopsy']}/reposition"
    job_id = api.post(url, role="lims", json=body).json()["id"]
    started = threading.Event()
    api.ctx.runner.active.loop.subscribe(lambda _r: started.set())
    assert started.wait(30)
    r = api.post("/api/v1/robot/stop", role="operator")
    assert r.status_code == 200
    assert r.json()["stopped_job_id"] == job_id
    assert r.json()["fault"] is not None
    # The answer comes once the robot is halted; the job ends within one control step.
    assert follow_events(api, job_id)[-1]["data"]["state"] == "stopped"
    job = api.get(f"/api/v1/jobs/{job_id}").json()
    assert job["state"] == "stopped"
    assert "emergency" in job["reason"]
    assert api.get("/api/v1/devices").json()["hexapod"]["fault"] is not None
    problem = assert_problem(api.post(url, role="lims", json={"max_iterations": 1}), 409)
    assert "clear-fault" in problem["detail"]
    q = api.get("/api/v1/devices").json()["robot"]["q"]
    r = api.post("/api/v1/robot/clear-fault", role="operator")
    assert r.status_code == 200
    assert r.json()["fault"] is None
    assert api.get("/api/v1/devices").json()["robot"]["q"] == q  # halted where it was
    r = api.post(url, role="lims", json={"max_iterations": 2})
    assert r.status_code == 202
    assert follow_events(api, r.json()["id"])[-1]["data"]["state"] == "failed"  # 2 iterations


def test_emergency_stop_without_a_job_still_faults(api: Api) -> None:
    r = api.post("/api/v1/robot/stop", role="operator")
    assert r.json() == {
        "fault": r.json()["fault"],
        "stopped_job_id": None,
        "message": r.json()["message"],
        "halt_confirmed": True,  # the simulated hexapod halts where it is, and says so
        "halted_q": api.get("/api/v1/devices").json()["robot"]["q"],
    }
    assert r.json()["fault"] is not None
    assert "confirmed" in r.json()["message"]
    assert api.post("/api/v1/robot/clear-fault", role="operator").json()["fault"] is None


def _ellipsoid_stl(path: Path) -> bytes:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=24)
    v = np.asarray(mesh.vertices) * np.array([1.6, 1.0, 0.5])
    mesh.vertices = o3d.utility.Vector3dVector(v)
    mesh.compute_triangle_normals()
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path.read_bytes()


def test_uploaded_mesh_is_placed_and_imaged(api: Api, tmp_path: Path) -> None:
    data = _ellipsoid_stl(tmp_path / "pebble.stl")
    files = {"file": ("pebble.stl", data, "model/stl")}
    r = api.post("/api/v1/sim/meshes", role="operator", files=files, data={"name": "pebble"})
    assert r.status_code == 201, r.text
    assert r.headers["location"] == "/api/v1/sim/meshes/pebble"
    mesh = r.json()
    assert not mesh["procedural"]
    np.testing.assert_allclose(sorted(mesh["extent_mm"]), [1.0, 2.0, 3.2], rtol=0.02)
    names = [m["name"] for m in api.get("/api/v1/sim/meshes", role="viewer").json()]
    assert {"fly", "branch", "pebble"} <= set(names)
    dup = api.post("/api/v1/sim/meshes", role="operator", files=files, data={"name": "pebble"})
    assert_problem(dup, 409)
    r = api.post(
        "/api/v1/sim/placement", role="operator", json={"sample": "pebble", "random": True}
    )
    assert r.status_code == 200
    assert r.json()["sample"] == "pebble"
    assert api.get("/api/v1/devices").json()["sample"] == "pebble"
    place(api, NEAR_POSE, sample="fly")


@pytest.mark.parametrize(
    ("filename", "content"),
    [("broken.stl", b"solid nothing\nendsolid\n"), ("notes.txt", b"hello")],
)
def test_bad_meshes_are_refused(api: Api, filename: str, content: bytes) -> None:
    files = {"file": (filename, content, "application/octet-stream")}
    r = api.post("/api/v1/sim/meshes", role="operator", files=files, data={"name": "bad-one"})
    assert_problem(r, 422)
    assert "bad-one" not in [m["name"] for m in api.get("/api/v1/sim/meshes").json()]


def test_a_mesh_over_the_upload_limit_is_413(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path, max_upload_bytes=1 << 20)) as api:
        files = {"file": ("huge.stl", b"x" * (2 << 20), "application/octet-stream")}
        r = api.post("/api/v1/sim/meshes", role="operator", files=files, data={"name": "huge"})
        assert_problem(r, 413)
        assert not (tmp_path / "meshes").exists()


def test_admin_deletes_biopsies_and_every_write_is_audited(api: Api) -> None:
    ids = register_and_acquire(api, external_id="PAT-DEL")
    place(api, NEAR_POSE)
    # The quarter preset's ICP scatters the rotation by ~0.03°: a tolerance above it.
    body = {"tol_r_deg": 0.05}
    job = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body).json()
    last = follow_events(api, job["id"])[-1]["data"]
    assert last["state"] == "converged", api.get(f"/api/v1/jobs/{job['id']}").json()["reason"]
    fu_id = last["followup_biopsy_id"]
    assert_problem(api.delete(f"/api/v1/biopsies/{ids['biopsy']}", role="operator"), 403)
    problem = assert_problem(api.delete(f"/api/v1/biopsies/{ids['biopsy']}"), 409)
    assert str(fu_id) in problem["detail"]
    assert api.delete(f"/api/v1/biopsies/{fu_id}").status_code == 204
    assert_problem(api.get(f"/api/v1/biopsies/{fu_id}/volume"), 404)
    assert api.delete(f"/api/v1/biopsies/{ids['biopsy']}").status_code == 204
    assert_problem(api.get(f"/api/v1/jobs/{job['id']}"), 404)  # its jobs went with it

    events = api.get("/api/v1/audit?limit=1000", role="admin").json()["items"]
    by_action = {e["action"]: e for e in events}
    for action in (
        "patient.create",
        "sample.create",
        "sim.placement",
        "biopsy.create",
        "job.create",
        "job.running",
        "job.converged",
        "biopsy.delete",
    ):
        assert action in by_action, action
    assert by_action["patient.create"]["actor"].startswith("lims-test#")
    assert by_action["sim.placement"]["actor"].startswith("operator-test#")
    assert by_action["biopsy.delete"]["actor"].startswith("admin-test#")
    assert all(api.tokens[r] not in str(events) for r in api.tokens)
