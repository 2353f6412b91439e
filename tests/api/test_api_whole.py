"""An API a generator serves whole (issue 26): every non-JSON representation its own route
with one content type (``…/trace.csv``, ``…/comparison.ply``; the old ``?format=`` forms
still answer, marked deprecated in the document), every download named for its patient,
sample and biopsy or job, and a job that says its sample, patient, rig time and its error
with the units named."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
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

from server.store.clouds import decode_ply


@pytest.fixture(scope="module")
def flow(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """One converged repositioning of patient ``PAT/0042:x`` (a name with characters a file
    name must not carry)."""
    with running_app(make_settings(tmp_path_factory.mktemp("whole"))) as api:
        ids = register_and_acquire(api, external_id="PAT/0042:x")
        place(api, NEAR_POSE)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json={})
        assert r.status_code == 202, r.text
        job = r.json()
        follow_events(api, job["id"])
        job = api.get(f"/api/v1/jobs/{job['id']}", role="viewer").json()
        assert job["state"] == "converged", job
        yield {"api": api, "ids": ids, "job": job}


def _filename(r: object) -> str:
    disposition = r.headers["content-disposition"]  # type: ignore[attr-defined]
    assert disposition.startswith('attachment; filename="'), disposition
    return str(disposition.split('filename="', 1)[1].rstrip('"'))


def test_a_job_names_its_sample_patient_rig_time_and_error(flow: dict) -> None:
    api: Api = flow["api"]
    job, ids = flow["job"], flow["ids"]
    assert (job["patient_id"], job["sample_id"]) == (ids["patient"], ids["sample"])
    rows = api.get(f"/api/v1/jobs/{job['id']}/trace", role="viewer").json()["rows"]
    assert job["rig_time_s"] == pytest.approx(rows[-1]["rig_time_s"])
    assert job["rig_time_s"] > rows[0]["rig_time_s"] > 0
    named = job["error_named"]
    assert named["t_mm"] == pytest.approx(job["error"][:3])
    assert named["theta_u_deg"] == pytest.approx(job["error"][3:])
    assert named["t_norm_um"] == pytest.approx(1000 * math.dist(job["error"][:3], (0, 0, 0)))
    assert named["rotation_deg"] == pytest.approx(math.dist(job["error"][3:], (0, 0, 0)))
    # The list says the same as the job's own answer.
    listed = api.get("/api/v1/jobs", role="viewer").json()["items"]
    assert [j for j in listed if j["id"] == job["id"]] == [job]


def test_each_representation_is_its_own_route_with_one_content_type(flow: dict) -> None:
    api: Api = flow["api"]
    doc = api.get("/openapi.json").json()["paths"]
    for path in ("/api/v1/jobs/{job_id}/trace.csv", "/api/v1/biopsies/{biopsy_id}/comparison.ply"):
        content = doc[path]["get"]["responses"]["200"]["content"]
        assert len(content) == 1, (path, content)
    assert list(doc["/api/v1/jobs/{job_id}/trace.csv"]["get"]["responses"]["200"]["content"]) == [
        "text/csv"
    ]
    for path in ("/api/v1/jobs/{job_id}/trace", "/api/v1/biopsies/{biopsy_id}/comparison"):
        op = doc[path]["get"]
        assert list(op["responses"]["200"]["content"]) == ["application/json"], path
        (fmt,) = [p for p in op["parameters"] if p["name"] == "format"]
        assert fmt["deprecated"] is True, fmt
        assert "deprecated" in fmt["description"]


def test_the_trace_csv_and_its_old_form(flow: dict) -> None:
    api: Api = flow["api"]
    job, ids = flow["job"], flow["ids"]
    r = api.get(f"/api/v1/jobs/{job['id']}/trace.csv", role="viewer")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    assert _filename(r) == f"octservo-PAT_0042_x-sample-{ids['sample']}-job-{job['id']}-trace.csv"
    lines = r.text.strip().splitlines()
    assert len(lines) == job["iteration"] + 1
    old = api.get(f"/api/v1/jobs/{job['id']}/trace?format=csv", role="viewer")
    assert old.status_code == 200 and old.text == r.text  # through the redirect
    # The old form's 200 is documented JSON only: the CSV is one hop away (307), where the
    # fuzzer found a text/csv 200 the contract did not name.
    hop = api.get(
        f"/api/v1/jobs/{job['id']}/trace?format=csv", role="viewer", follow_redirects=False
    )
    assert hop.status_code == 307
    assert hop.headers["location"] == f"/api/v1/jobs/{job['id']}/trace.csv"
    assert_problem(api.get("/api/v1/jobs/999/trace?format=csv", role="viewer"), 404)
    assert_problem(api.get("/api/v1/jobs/999/trace.csv", role="viewer"), 404)


def test_the_comparison_ply_and_its_old_form(flow: dict) -> None:
    api: Api = flow["api"]
    fu, ref, sample = (
        flow["job"]["followup_biopsy_id"],
        flow["ids"]["biopsy"],
        flow["ids"]["sample"],
    )
    comparison = api.get(f"/api/v1/biopsies/{fu}/comparison", role="viewer").json()
    assert comparison["cloud_url"] == f"/api/v1/biopsies/{fu}/comparison.ply"
    r = api.get(comparison["cloud_url"], role="viewer")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/octet-stream"
    assert (
        _filename(r) == f"octservo-PAT_0042_x-sample-{sample}-biopsy-{fu}-vs-{ref}-comparison.ply"
    )
    ply = decode_ply(r.content)
    assert len(ply) == comparison["distances"]["n_points"]
    assert ply.intensity is not None
    np.testing.assert_allclose(ply.intensity.max(), comparison["distances"]["max_mm"], rtol=1e-5)
    old = api.get(f"/api/v1/biopsies/{fu}/comparison?format=ply", role="viewer")
    assert old.status_code == 200 and old.content == r.content
    # A reference has nothing to compare with: a problem in words, on either route.
    problem = assert_problem(api.get(f"/api/v1/biopsies/{ref}/comparison.ply", role="viewer"), 409)
    assert "is a reference" in problem["detail"]


def test_the_volume_and_cloud_are_named_for_patient_sample_and_biopsy(flow: dict) -> None:
    api: Api = flow["api"]
    ref, sample = flow["ids"]["biopsy"], flow["ids"]["sample"]
    stem = f"octservo-PAT_0042_x-sample-{sample}-biopsy-{ref}"
    r = api.get(f"/api/v1/biopsies/{ref}/volume", role="viewer")
    assert r.status_code == 200 and _filename(r) == f"{stem}-volume.ome.zarr.zip"
    r = api.get(f"/api/v1/biopsies/{ref}/cloud.ply", role="viewer")
    assert r.status_code == 200 and _filename(r) == f"{stem}-cloud.ply"
    # A slice is shown, not downloaded; saved, it is named too.
    r = api.get(f"/api/v1/biopsies/{ref}/slices?axis=x&index=3", role="viewer")
    assert r.headers["content-disposition"] == f'inline; filename="{stem}-slice-x-3.png"'
    r = api.get(f"/api/v1/biopsies/{ref}/slices?axis=surface", role="viewer")
    assert r.headers["content-disposition"] == f'inline; filename="{stem}-slice-surface.png"'


def test_bad_requests_to_the_new_routes_are_problems_in_words(flow: dict) -> None:
    api: Api = flow["api"]
    problem = assert_problem(api.get("/api/v1/jobs/abc/trace.csv", role="viewer"), 422)
    assert "path.job_id" in problem["detail"]
    assert_problem(api.get("/api/v1/biopsies/999/comparison.ply", role="viewer"), 404)
    assert_problem(api.get("/api/v1/jobs/1/trace.csv", role=None), 401)
    problem = assert_problem(api.get("/api/v1/jobs/1/trace?format=xml", role="viewer"), 422)
    assert "query.format" in problem["detail"], problem
