"""A repositioning to a reference taken on another scan grid is refused before anything
moves, in words that name both grids and what to do (found trying the product off its tuned
paths: a reference taken under ``serve --preset full``, repositioned under ``--preset half``
with the same data dir, ended "too few points: 340 < 361 (the sample is not in view ...)"
with the fly in view; the other way round it converged "within 0.05°" 0.079° off)."""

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
