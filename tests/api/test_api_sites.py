"""Marked sites (issue 23, point 1): a pathologist marks a disc on a reference biopsy; it is
listed, removed, audited, refused in words outside the scanned field, off the sample, with a
radius out of bounds or on a follow-up, and deleted with its biopsy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from kits.api_testkit import (
    NEAR_POSE,
    assert_problem,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.store import repository as repo


def _centre_on_sample(api: Any, biopsy_id: int) -> list[float]:
    """A point of the reference's surface (its cloud's median x, y)."""
    with api.ctx.db.session() as s:
        biopsy = repo.get_biopsy(s, biopsy_id)
        cloud = repo.open_biopsy_cloud(biopsy, api.ctx.data_dir)
    return [float(v) for v in np.median(cloud.points_mm[:, :2], axis=0)]


def test_sites_are_marked_listed_removed_and_audited(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        path = f"/api/v1/biopsies/{ids['biopsy']}/sites"
        centre = _centre_on_sample(api, ids["biopsy"])
        body = {"label": "  vein crossing ", "center_mm": centre, "radius_mm": 0.5}

        assert_problem(api.post(path, role="viewer", json=body), 403)
        r = api.post(path, role="operator", json=body)
        assert r.status_code == 201, r.text
        site = r.json()
        assert site["label"] == "vein crossing"
        assert site["center_mm"] == centre and site["radius_mm"] == 0.5
        assert site["n_points"] >= 20 and site["created_by"].startswith("operator-test")
        assert r.headers["Location"] == f"{path}/{site['id']}"
        second = api.post(path, role="operator", json=body | {"label": "b", "radius_mm": 0.25})
        assert second.status_code == 201, second.text

        listed = api.get(path, role="viewer").json()
        assert [s["id"] for s in listed] == [site["id"], second.json()["id"]]
        assert listed[0]["n_points"] is None  # only the mark's answer counts them
        assert api.get(f"{path}/{site['id']}", role="viewer").json()["label"] == "vein crossing"

        audit = api.get("/api/v1/audit", params={"target": f"site/{site['id']}"}).json()
        assert audit["items"][0]["action"] == "site.create"
        assert audit["items"][0]["actor"] == site["created_by"]
        assert audit["items"][0]["detail"]["biopsy_id"] == ids["biopsy"]

        assert_problem(api.delete(f"{path}/{site['id']}", role="viewer"), 403)
        assert api.delete(f"{path}/{site['id']}", role="operator").status_code == 204
        assert [s["id"] for s in api.get(path, role="viewer").json()] == [second.json()["id"]]
        audit = api.get("/api/v1/audit", params={"target": f"site/{site['id']}"}).json()
        assert [e["action"] for e in audit["items"]] == ["site.delete", "site.create"]
        assert audit["items"][0]["detail"]["label"] == "vein crossing"
        problem = assert_problem(api.delete(f"{path}/{site['id']}", role="operator"), 404)
        assert "no site" in problem["detail"]
        assert_problem(api.get("/api/v1/biopsies/999/sites", role="viewer"), 404)

        # Deleted with its biopsy (admin), the delete's audit counting it.
        assert api.delete(f"/api/v1/biopsies/{ids['biopsy']}").status_code == 204
        with api.ctx.db.session() as s:
            assert repo.list_sites(s, ids["biopsy"]) == []
        audit = api.get("/api/v1/audit", params={"target": f"biopsy/{ids['biopsy']}"}).json()
        assert audit["items"][0]["detail"]["deleted_sites"] == 1


def test_sites_are_refused_in_words(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        path = f"/api/v1/biopsies/{ids['biopsy']}/sites"
        centre = _centre_on_sample(api, ids["biopsy"])
        fov = api.get(f"/api/v1/biopsies/{ids['biopsy']}").json()["device_settings"]["fov_mm"]

        def refused(body: dict[str, Any], status: int = 422) -> str:
            full = {"label": "s", "center_mm": centre, "radius_mm": 0.3} | body
            problem = assert_problem(api.post(path, role="operator", json=full), status)
            return str(problem)

        assert "scanned field" in refused({"center_mm": [fov[0] - 0.1, centre[1]]})
        assert "scanned field" in refused({"center_mm": [-1.0, centre[1]]})
        assert "radius_mm" in refused({"radius_mm": 0.01})
        assert "radius_mm" in refused({"radius_mm": 5.0})
        assert "radius_mm" in refused({"radius_mm": "0.3"})
        assert "surface points" in refused({"center_mm": [0.3, 0.3], "radius_mm": 0.2})
        assert "label" in refused({"label": "   "})
        assert "center_mm" in refused({"center_mm": [1.0]})
        assert "extra" in refused({"depth_mm": 1.0}).lower() or "depth_mm" in refused(
            {"depth_mm": 1.0}
        )
        assert api.get(path, role="viewer").json() == []  # nothing was stored

        # A follow-up has no sites of its own: its reference's are the ones.
        r = api.post(
            f"/api/v1/samples/{ids['sample']}/biopsies",
            role="operator",
            json={"role": "follow-up", "reference_biopsy_id": ids["biopsy"]},
        )
        assert r.status_code == 201, r.text
        follow_up = r.json()["id"]
        problem = assert_problem(
            api.post(
                f"/api/v1/biopsies/{follow_up}/sites",
                role="operator",
                json={"label": "s", "center_mm": centre, "radius_mm": 0.3},
            ),
            409,
        )
        assert f"reference {ids['biopsy']}" in problem["detail"]


def test_a_repositioning_to_a_site_reports_its_estimated_tre(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        centre = _centre_on_sample(api, ids["biopsy"])
        r = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/sites",
            role="operator",
            json={"label": "s", "center_mm": centre, "radius_mm": 0.5},
        )
        assert r.status_code == 201, r.text
        site_id = r.json()["id"]
        path = f"/api/v1/biopsies/{ids['biopsy']}/reposition"
        problem = assert_problem(api.post(path, role="lims", json={"site_id": 999}), 422)
        assert "has no site 999" in problem["detail"]
        problem = assert_problem(
            api.post(path, role="lims", json={"site_id": site_id, "method": "pca"}), 422
        )
        assert "pca+icp" in problem["detail"]

        place(api, NEAR_POSE)
        r = api.post(path, role="lims", json={"site_id": site_id, "strategy": "fast"})
        assert r.status_code == 202, r.text
        assert r.json()["params"]["site_id"] == site_id
        follow_events(api, r.json()["id"])
        job = api.get(f"/api/v1/jobs/{r.json()['id']}", role="viewer").json()
        # Converged, or settled with its bound (a quarter grid's window can read 0.2° off
        # one scan, and the bound weighs it): either reports the site's TRE.
        assert job["state"] in ("converged", "settled"), job["reason"]
        # The ideal scanner's unchanged sample: well under a micrometre or two, never 0.
        assert 0.0 < job["site_tre_estimate_um"] < 5.0
        trace = api.get(f"/api/v1/jobs/{job['id']}/trace", role="viewer").json()
        assert trace["rows"][-1]["extra"]["site_tre_estimate_um"] == job["site_tre_estimate_um"]
        follow_up = api.get(f"/api/v1/biopsies/{job['followup_biopsy_id']}", role="viewer").json()
        assert 0.0 < follow_up["quality"]["site_tre_estimate_um"] < 5.0

        plain = api.post(path, role="lims", json={"strategy": "fast", "acquire_followup": False})
        assert plain.status_code == 202, plain.text
        follow_events(api, plain.json()["id"])
        assert api.get(f"/api/v1/jobs/{plain.json()['id']}").json()["site_tre_estimate_um"] is None
