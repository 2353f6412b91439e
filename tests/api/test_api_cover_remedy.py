"""A cover whose reflection blanks the sample, through the API (issue 21): the job fails at its
first scan, in words, and its ``remedy`` is structured (``tilt_cover``: which cover, the tilt
a hand gives it, what it does), where a sample blank for another reason (nothing under the
beam) gets no tilt."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from kits.api_testkit import (
    NEAR_POSE,
    REFERENCE_POSE,
    Api,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

#: A coverslip facing the beam (the artefacts set's test 5): it clips the camera everywhere.
LEVEL_COVERSLIP = {"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 0.0}}
#: The kit's poses 0.8 mm deeper, as the artefacts set's test 5 lays them: at the kit's depth
#: the ant's top lies ~0.4 mm under the top of the range, so a glass resting over it (the
#: simulator no longer lets a coverslip pass through the sample) would face the beam at the
#: range's top, where a cover is misread.
DEEPER_MM = 0.8
REFERENCE_DEEP = (*REFERENCE_POSE[:2], REFERENCE_POSE[2] + DEEPER_MM, *REFERENCE_POSE[3:])
NEAR_DEEP = (*NEAR_POSE[:2], NEAR_POSE[2] + DEEPER_MM, *NEAR_POSE[3:])


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, int]]:
    """The app at ``rig`` realism, and a reference biopsy of the ant taken without a cover
    (the fly's brighter surface shows through a level coverslip's streak at this grid)."""
    settings = make_settings(tmp_path_factory.mktemp("cover"), realism="rig", preset="half")
    with running_app(settings) as api:
        place(api, REFERENCE_DEEP, sample="ant")
        yield api, register_and_acquire(api)["biopsy"]


def _reposition(api: Api, biopsy: int) -> dict:
    r = api.post(f"/api/v1/biopsies/{biopsy}/reposition", role="lims", json={})
    assert r.status_code == 202, r.text
    follow_events(api, r.json()["id"])
    job = api.get(f"/api/v1/jobs/{r.json()['id']}", role="viewer").json()
    assert isinstance(job, dict)
    return job


def test_a_level_coverslip_ends_the_job_with_a_tilt_remedy(api: tuple[Api, int]) -> None:
    client, biopsy = api
    place(client, NEAR_DEEP, artefacts=LEVEL_COVERSLIP)
    job = _reposition(client, biopsy)
    assert job["state"] == "failed" and "too few points" in job["reason"], job
    remedy = job["remedy"]
    assert remedy is not None and remedy["kind"] == "tilt_cover", job
    assert remedy["cover"] == "coverslip"
    assert 2.0 <= remedy["tilt_deg"] <= 3.0  # off the fibre, its faces still showing
    assert remedy["seen_tilt_deg"] < 1.3  # what blanks: within ~1.3° of facing the beam
    assert remedy["saturated"] >= 0.5 and remedy["blanked"] >= 0.5
    assert remedy["depth_mm"] > 0.0
    assert "tilt the coverslip by 2-3°" in remedy["words"]
    assert remedy["words"].removesuffix(", then start again") in job["reason"]  # the same
    assert "clips the camera" in remedy["why"]


def test_a_sample_blank_for_another_reason_gets_no_tilt(api: tuple[Api, int]) -> None:
    """Nothing under the beam (no cover; the platform jogged 9 mm aside, the ant with it, out
    of the 8 mm field): the job fails as before, "not in view", with no tilt to follow."""
    client, biopsy = api
    place(client, NEAR_DEEP, artefacts={})
    for _ in range(9):
        r = client.post("/api/v1/robot/jog", role="operator", json={"translation_mm": [1, 0, 0]})
        assert r.status_code == 200, r.text
    job = _reposition(client, biopsy)
    assert job["state"] == "failed" and "too few points" in job["reason"], job
    assert "not in view" in job["reason"] and "blanks" not in job["reason"], job
    assert job["remedy"] is None, job
