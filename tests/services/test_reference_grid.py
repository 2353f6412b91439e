"""Repositionings no scan could serve are refused at the start, before anything moves. One
to a reference taken on another scan grid, in words that name both grids and what to do
(found trying the product off its tuned paths: a reference taken under ``serve --preset
full``, repositioned under ``--preset half`` with the same data dir, ended "too few points:
340 < 361 (the sample is not in view ...)" with the fly in view; the other way round it
converged "within 0.05°" 0.079° off); one asking more points than the reference kept."""

from __future__ import annotations

from pathlib import Path

from kits.api_testkit import make_settings, register_and_acquire, running_app

from server.devices.presets import PRESETS
from server.services.repositioning import grid_problem
from server.store.models import Biopsy


def test_a_reference_of_another_grid_is_refused_with_both_grids_named(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path, preset="quarter")) as api:
        ids = register_and_acquire(api)
    with running_app(make_settings(tmp_path, preset="half")) as api:
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json={})
        assert r.status_code == 409, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        problem = r.json()
        assert problem["type"].endswith(":reference-grid")
        detail = problem["detail"]
        assert "quarter grid" in detail and "half grid" in detail
        assert "--preset quarter" in detail and "new reference" in detail
        assert api.get("/api/v1/jobs", role="viewer").json()["items"] == []  # nothing stored


def test_the_same_grid_or_one_it_cannot_tell_is_not_refused() -> None:
    same = Biopsy(id=1, device_settings={"preset": "half"})
    assert grid_problem(same, PRESETS["half"]) is None
    replay = Biopsy(id=2, device_settings={"preset": "replay"})
    assert grid_problem(replay, PRESETS["full"]) is None
    assert grid_problem(Biopsy(id=3, device_settings={}), PRESETS["full"]) is None
    assert grid_problem(same, PRESETS["full"]) is not None


def test_a_min_points_beyond_the_references_own_is_refused(tmp_path: Path) -> None:
    """Asked for more points than the reference itself kept, a job ended "too few points:
    340 < 5000 (the sample is not in view ...)" with the fly in view: refused at the start."""
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        path = f"/api/v1/biopsies/{ids['biopsy']}/reposition"
        r = api.post(path, role="lims", json={"min_points": 1_000_000})
        assert r.status_code == 422, r.text
        assert r.json()["type"].endswith(":min-points")
        assert "no scan of this sample can keep that many" in r.json()["detail"]
        assert api.get("/api/v1/jobs", role="viewer").json()["items"] == []
        assert api.post(path, role="lims", json={"min_points": 60}).status_code == 202
