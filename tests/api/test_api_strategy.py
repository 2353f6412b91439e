"""The fast strategy through the API: asked for, stored with the job, its patterns in the
trace, its verdict in words; the API's default (the console's), the paper's a choice away."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import NEAR_POSE, follow_events, make_settings, place, register_and_acquire
from kits.api_testkit import running_app as running


def test_a_fast_repositioning_converges_on_the_references_pattern(tmp_path: Path) -> None:
    with running(make_settings(tmp_path / "d", preset="half")) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        r = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/reposition",
            role="operator",
            json={"strategy": "fast"},
        )
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        events = follow_events(api, job_id)
        final = events[-1]["data"]
        assert final["state"] == "converged", final
        # The simulator takes windows: the verdict's last scan is one that holds the whole
        # sample, the run's full-field look showing nothing beyond it (issue 27).
        assert (
            "the last on a window of it with the whole sample inside and the full field's look"
            " showing nothing beyond it" in final["reason"]
        ), final["reason"]
        job = api.get(f"/api/v1/jobs/{job_id}", role="viewer").json()
        assert job["params"]["strategy"] == "fast"
        assert (job["params"]["tol_t_mm"], job["params"]["tol_r_deg"]) == (0.005, 0.05)
        trace = api.get(f"/api/v1/jobs/{job_id}/trace", role="viewer").json()["rows"]
        patterns = [row["extra"]["pattern"] for row in trace]
        assert patterns[0] == "half/2"
        assert patterns[-1].startswith("half@")  # a window of the half grid: "half@i0,j0"


def test_the_api_default_is_the_consoles(tmp_path: Path) -> None:
    """One set of defaults (issue 26): the document's defaults, which the console fills its
    form from, are the fast strategy's, and an empty body runs them."""
    with running(make_settings(tmp_path / "d")) as api:
        schema = api.get("/openapi.json", role=None).json()
        props = schema["components"]["schemas"]["RepositionRequest"]["properties"]
        assert props["strategy"]["default"] == "fast"
        assert set(props["strategy"]["enum"]) == {"paper", "fast"}
        fast = (
            props["tol_t_mm"]["x-default-by-strategy"]["fast"]["pca+icp"],
            props["tol_r_deg"]["x-default-by-strategy"]["fast"]["pca+icp"],
        )
        assert fast == (0.005, 0.05)
        ids = register_and_acquire(api)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims")
        assert r.status_code == 202, r.text
        params = r.json()["params"]
        assert params["strategy"] == "fast" and params["method"] == "pca+icp"
        assert (params["tol_t_mm"], params["tol_r_deg"]) == fast
        follow_events(api, r.json()["id"])
