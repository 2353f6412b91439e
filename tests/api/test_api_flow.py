"""The whole LIMS flow over the REST API, on the quarter preset with a real SQLite file and
on PostgreSQL:
register, acquire a reference, put the sample back, reposition, follow the events until
``converged``, read and download the follow-up, compare."""

from __future__ import annotations

import io
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import BACKENDS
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
from zarr.storage import ZipStore

from server.geometry.transforms import pose_error, pose_to_T
from server.store.clouds import decode_ply


@pytest.fixture(scope="module", params=BACKENDS)
def flow(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict]:
    """One repositioning, run once for the module's tests (with the viser scene on), on
    each database backend (SQLite in the data dir, PostgreSQL: ``conftest``)."""
    data_dir = tmp_path_factory.mktemp("flow")
    url = request.getfixturevalue("pg").new_database() if request.param == "postgresql" else None
    with running_app(make_settings(data_dir, viser_port=0, database_url=url)) as api:
        ids = register_and_acquire(api)
        placed = place(api, NEAR_POSE)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json={})
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/api/v1/jobs/{job['id']}"
        events = follow_events(api, job["id"])
        yield {"api": api, "ids": ids, "job": job, "events": events, "placed": placed}


def test_reposition_converges_and_stores_the_follow_up(flow: dict) -> None:
    api: Api = flow["api"]
    job, events = flow["job"], flow["events"]
    assert job["state"] == "queued"
    assert job["biopsy_id"] == flow["ids"]["biopsy"]
    assert job["followup_biopsy_id"] is None
    assert {"id", "state", "reason", "iteration", "error", "biopsy_id"} <= set(job)

    # The stream: queued, running, one event per iteration, the terminal state; ids increase.
    ids = [e["id"] for e in events]
    assert ids == sorted(ids)
    assert len(set(ids)) == len(ids)
    assert [e["data"]["state"] for e in events if e["event"] == "state"] == [
        "queued",
        "running",
        "converged",
    ]
    iterations = [e["data"] for e in events if e["event"] == "iteration"]
    assert [it["iteration"] for it in iterations] == list(range(len(iterations)))
    assert 3 <= len(iterations) <= 100
    final = events[-1]["data"]
    assert final["followup_biopsy_id"] is not None

    # An empty body runs the console's defaults: the fast strategy at 5 µm / 0.05°.
    r = api.get(f"/api/v1/jobs/{job['id']}", role="viewer")
    done = r.json()
    assert done["params"]["strategy"] == "fast"
    assert (done["params"]["tol_t_mm"], done["params"]["tol_r_deg"]) == (0.005, 0.05)
    # The first iteration saw the placement's error; the last is within tolerance.
    e0, e_last = np.array(iterations[0]["error"]), np.array(iterations[-1]["error"])
    assert np.linalg.norm(e0[:3]) > 0.1
    assert np.linalg.norm(e_last[:3]) < 0.005
    assert np.linalg.norm(e_last[3:]) < 0.05

    assert done["state"] == "converged"
    assert done["iteration"] == len(iterations)
    assert done["followup_biopsy_id"] == final["followup_biopsy_id"]
    np.testing.assert_allclose(done["error"], iterations[-1]["error"])

    r = api.get(f"/api/v1/biopsies/{done['followup_biopsy_id']}", role="viewer")
    fu = r.json()
    assert fu["role"] == "follow-up"
    assert fu["reference_biopsy_id"] == flow["ids"]["biopsy"]
    assert fu["sample_id"] == flow["ids"]["sample"]
    assert fu["n_points"] > 200
    T_fu = np.array(fu["T_oct_sample"])
    T_ref = np.array(api.get(f"/api/v1/biopsies/{flow['ids']['biopsy']}").json()["T_oct_sample"])
    residual = pose_error(T_ref, T_fu)
    assert np.linalg.norm(residual[:3]) < 0.01
    assert np.linalg.norm(residual[3:]) < 0.1
    # The viser scene got every iteration.
    assert api.ctx.scene is not None
    assert api.ctx.scene.updates == len(iterations)


def test_placement_answers_the_true_pose(flow: dict) -> None:
    placed = flow["placed"]
    T = np.array(placed["T_oct_sample"])
    np.testing.assert_allclose(pose_error(pose_to_T(NEAR_POSE), T), 0.0, atol=1e-9)
    np.testing.assert_allclose(placed["translation_mm"] + placed["rotation_deg"], NEAR_POSE)
    assert placed["visible_margin_mm"] > 0


def test_reference_biopsy_is_at_the_placed_pose(flow: dict) -> None:
    api: Api = flow["api"]
    b = api.get(f"/api/v1/biopsies/{flow['ids']['biopsy']}", role="viewer").json()
    assert b["role"] == "reference"
    assert b["reference_biopsy_id"] is None
    assert {"id", "sample_id", "role", "acquired_at", "T_oct_sample", "n_points"} <= set(b)
    # The PCA frame of the visible surface sits near the placed sample frame (same mm scale).
    err = pose_error(pose_to_T(REFERENCE_POSE), np.array(b["T_oct_sample"]))
    assert np.linalg.norm(err[:3]) < 0.5
    assert b["device_settings"]["preset"] == "quarter"
    np.testing.assert_allclose(pose_to_T(b["pose"]), b["T_oct_sample"], atol=1e-9)


def test_volume_download_reopens_with_zarr_at_its_voxel_size(flow: dict, tmp_path: Path) -> None:
    api: Api = flow["api"]
    job = api.get(f"/api/v1/jobs/{flow['job']['id']}").json()
    r = api.get(f"/api/v1/biopsies/{job['followup_biopsy_id']}/volume", role="viewer")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/zip"
    path = tmp_path / "followup.ome.zarr.zip"
    path.write_bytes(r.content)
    group = zarr.open_group(ZipStore(path, mode="r"), mode="r")
    multiscale = group.attrs["multiscales"][0]
    scale = multiscale["datasets"][0]["coordinateTransformations"][0]["scale"]
    devices = api.get("/api/v1/devices", role="viewer").json()
    dx, dy, dz = devices["grid"]["voxel_size_um"]
    np.testing.assert_allclose(scale, [dz, dy, dx])  # NGFF order z, y, x
    assert [a["unit"] for a in multiscale["axes"]] == ["micrometer"] * 3
    arr = group[multiscale["datasets"][0]["path"]]
    nx, ny, nz = devices["grid"]["shape"]
    assert arr.shape == (nz, ny, nx)
    assert arr.dtype == np.uint8
    assert int(np.asarray(arr[:]).max()) > 0


def test_cloud_download_is_the_stored_ply(flow: dict) -> None:
    api: Api = flow["api"]
    bid = flow["ids"]["biopsy"]
    r = api.get(f"/api/v1/biopsies/{bid}/cloud.ply", role="viewer")
    assert r.status_code == 200
    cloud = decode_ply(r.content)
    assert len(cloud) == api.get(f"/api/v1/biopsies/{bid}").json()["n_points"]


def test_comparison_of_the_follow_up(flow: dict) -> None:
    api: Api = flow["api"]
    job = api.get(f"/api/v1/jobs/{flow['job']['id']}").json()
    fu_id = job["followup_biopsy_id"]
    r = api.get(f"/api/v1/biopsies/{fu_id}/comparison", role="viewer")
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["reference_biopsy_id"] == flow["ids"]["biopsy"]
    d = c["distances"]
    assert d["n_points"] == api.get(f"/api/v1/biopsies/{fu_id}").json()["n_points"]
    assert 0 <= d["median_mm"] <= d["p95_mm"] <= d["max_mm"]
    # The same sample back at the same pose: the surfaces coincide to well within 20 µm.
    assert d["p95_mm"] < 0.02
    assert d["within_20um_fraction"] > 0.9
    assert sum(d["histogram_counts"]) == d["n_points"]
    assert c["residual_translation_mm"] == pytest.approx(np.linalg.norm(c["residual_error"][:3]))
    r = api.get(c["cloud_url"], role="viewer")
    ply = decode_ply(r.content)
    assert len(ply) == d["n_points"]
    assert ply.colors is not None
    assert ply.intensity is not None
    assert float(ply.intensity.max()) == pytest.approx(d["max_mm"], rel=1e-5)
    # A reference has nothing to compare against.
    assert_problem(api.get(f"/api/v1/biopsies/{flow['ids']['biopsy']}/comparison"), 409)


def test_trace_as_json_and_csv(flow: dict) -> None:
    api: Api = flow["api"]
    jid = flow["job"]["id"]
    rows = api.get(f"/api/v1/jobs/{jid}/trace", role="viewer").json()["rows"]
    streamed = [e["data"] for e in flow["events"] if e["event"] == "iteration"]
    assert len(rows) == len(streamed)
    np.testing.assert_allclose([r["error"] for r in rows], [s["error"] for s in streamed])
    assert {"acquire", "control", "move"} <= set(rows[0]["timings_s"])
    r = api.get(f"/api/v1/jobs/{jid}/trace?format=csv", role="viewer")
    assert r.headers["content-type"].startswith("text/csv")
    lines = r.text.strip().splitlines()
    header = lines[0].split(",")
    assert len(lines) == len(rows) + 1
    col = header.index("e_tx_mm")
    assert float(lines[1].split(",")[col]) == pytest.approx(rows[0]["error"][0])


def test_events_resume_after_last_event_id(flow: dict) -> None:
    api: Api = flow["api"]
    full = flow["events"]
    middle = full[len(full) // 2]["id"]
    resumed = follow_events(api, flow["job"]["id"], last_event_id=middle)
    assert [e["id"] for e in resumed] == [e["id"] for e in full if e["id"] > middle]
    assert resumed[-1]["data"]["state"] == "converged"
    assert resumed == [e for e in full if e["id"] > middle]


def test_slices_are_pngs_at_physical_aspect(flow: dict) -> None:
    from PIL import Image

    api: Api = flow["api"]
    bid = flow["ids"]["biopsy"]
    grid = api.get("/api/v1/devices").json()["grid"]
    fov_x, fov_y, fov_z = grid["fov_mm"]
    for axis, (w_mm, h_mm) in {
        "y": (fov_x, fov_z),
        "x": (fov_y, fov_z),
        "enface": (fov_x, fov_y),
    }.items():
        r = api.get(f"/api/v1/biopsies/{bid}/slices?axis={axis}", role="viewer")
        assert r.status_code == 200
        assert r.headers["content-type"] == "image/png"
        w, h = Image.open(io.BytesIO(r.content)).size
        assert w / h == pytest.approx(w_mm / h_mm, rel=0.02)
    assert_problem(api.get(f"/api/v1/biopsies/{bid}/slices?axis=x&index=100000"), 422)


def test_metrics_report_the_run(flow: dict) -> None:
    api: Api = flow["api"]
    r = api.get("/metrics", role="viewer")
    assert r.status_code == 200
    text = r.text
    n = len([e for e in flow["events"] if e["event"] == "iteration"])
    assert 'octservo_jobs{rig="sim",state="converged"} 1.0' in text
    assert f'octservo_servo_iterations_total{{rig="sim"}} {float(n)}' in text
    assert f'octservo_servo_iteration_period_seconds_count{{rig="sim"}} {float(n - 1)}' in text
    assert 'octservo_servo_stage_seconds_count{rig="sim",stage="acquire"}' in text
    assert 'octservo_servo_translation_error_mm{rig="sim"}' in text
    # Convergence, estimate noise and faults (issue 13): one converged job of n iterations.
    assert 'octservo_job_convergence_iterations_count{rig="sim"} 1.0' in text
    assert f'octservo_job_convergence_iterations_sum{{rig="sim"}} {float(n)}' in text
    assert 'octservo_job_convergence_rig_seconds_count{rig="sim"} 1.0' in text
    assert f'octservo_estimate_innovation_mm_count{{rig="sim"}} {float(n)}' in text
    assert 'octservo_hexapod_faulted{rig="sim"} 0.0' in text
    connected = [ln for ln in text.splitlines() if ln.startswith("octservo_device_connected{")]
    assert any(
        'device="scanner"' in ln and 'rig="sim"' in ln and ln.endswith(" 1.0") for ln in connected
    )
    assert 'octservo_store_write_failures_total{rig="sim"} 0.0' in text
    # Every sample names its rig.
    samples = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert all('rig="sim"' in line for line in samples), [
        line for line in samples if 'rig="sim"' not in line
    ]


def test_health_and_readiness_for_a_supervisor(flow: dict, tmp_path: Path) -> None:
    api: Api = flow["api"]
    live = api.get("/healthz", role=None)
    assert live.status_code == 200
    assert live.json()["status"] == "ok"
    ready = api.get("/readyz", role=None)
    assert ready.status_code == 200, ready.text
    assert ready.json()["checks"] == {"database": "ok", "store": "ok", "rig": "ok"}
    assert ready.json()["rig_id"] == "sim"
    # A device that stops answering makes it not ready, with a reason and no server path.
    hexapod = api.ctx.rig.hexapod
    cls = type(hexapod)
    original = cls.connected
    try:
        cls.connected = property(lambda self: False)  # type: ignore[assignment]
        down = api.get("/readyz", role=None)
    finally:
        cls.connected = original  # type: ignore[assignment]
    assert down.status_code == 503
    assert down.json()["checks"]["rig"] == "not connected: hexapod"
    assert str(api.ctx.settings.data_dir) not in down.text
    assert api.get("/readyz", role=None).status_code == 200


def test_one_job_per_rig(tmp_path: Path) -> None:
    """A second job, a reference acquisition or a placement while a job runs: 409. Then a
    LIMS stop ends the job within one control step."""
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        first_iteration = threading.Event()
        body = {
            "strategy": "paper",
            "control_step_s": 0.01,
            "max_iterations": 1000,
            "k_diverging": 100,
        }  # slow, steady
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body)
        assert r.status_code == 202
        job_id = r.json()["id"]
        active = api.ctx.runner.active
        assert active is not None
        assert active.job_id == job_id
        active.loop.subscribe(lambda _record: first_iteration.set())
        assert first_iteration.wait(30)
        for method, path in [
            ("POST", f"/api/v1/biopsies/{ids['biopsy']}/reposition"),
            ("POST", f"/api/v1/samples/{ids['sample']}/biopsies"),
            ("POST", "/api/v1/sim/placement"),
        ]:
            kw = {"json": {"random": True, "seed": 1}} if path.endswith("placement") else {}
            problem = assert_problem(api.request(method, path, role="operator", **kw), 409)
            assert f"servo job {job_id}" in problem["detail"]
        r = api.post(f"/api/v1/jobs/{job_id}/stop", role="lims")
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "stopped"
        assert "lims-test" in r.json()["reason"]
        assert api.get("/api/v1/devices").json()["hexapod"]["fault"] is None
        assert_problem(api.post(f"/api/v1/jobs/{job_id}/stop", role="lims"), 409)
        events = follow_events(api, job_id)
        assert events[-1]["data"]["state"] == "stopped"


@pytest.mark.slow
def test_table2_trial_5_over_the_api(tmp_path: Path) -> None:
    """The paper's test 5 (fly; ~3 mm, ~21° initial error) through the LIMS flow."""
    reference = (5.265, 3.93, 0.482, -2.92, -0.704, -5.934)
    initial = (2.8, 6.0, 0.7, -2.8, 1.9, 15.5)
    with running_app(make_settings(tmp_path, preset="half")) as api:
        r = api.post("/api/v1/patients", role="lims", json={"external_id": "T5"})
        sample = api.post(
            f"/api/v1/patients/{r.json()['id']}/samples",
            role="lims",
            json={"label": "fly", "kind": "insect"},
        ).json()
        place(api, reference, sample="fly")
        ref = api.post(f"/api/v1/samples/{sample['id']}/biopsies", role="operator").json()
        place(api, initial)
        job = api.post(f"/api/v1/biopsies/{ref['id']}/reposition", role="lims", json={}).json()
        events = follow_events(api, job["id"])
        assert events[-1]["data"]["state"] == "converged", events[-1]
        first = np.array(next(e for e in events if e["event"] == "iteration")["data"]["error"])
        assert np.linalg.norm(first[:3]) > 2.0
        assert np.linalg.norm(first[3:]) > 15.0
        truth = api.ctx.rig.sim.true_T_oct_sample()
        true_error = pose_error(pose_to_T(reference), truth)
        # The paper's accuracy: 0.052 mm, 0.41° (our rig's calibration error is 1°, 0.2 mm).
        assert np.linalg.norm(true_error[:3]) < 0.1
        assert np.linalg.norm(true_error[3:]) < 1.0
        fu = api.get(f"/api/v1/biopsies/{events[-1]['data']['followup_biopsy_id']}/comparison")
        assert fu.json()["distances"]["median_mm"] < 0.02
