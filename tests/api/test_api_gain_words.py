"""Gains in the form's words (issue 26): a refused λΔt names its two fields with the form's
labels (λt, Δt) and reads in the request's own field names; pydantic's errors carry the
label too; gains that will not change the steps as their values suggest say so in the job's
warnings (λt 0.3 / λr 0.05 with the default Δt step exactly as λt 3 / λr 0.52 do)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from kits.api_testkit import Api, assert_problem, make_settings, register_and_acquire
from kits.api_testkit import running_app as running


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, int]]:
    with running(make_settings(tmp_path_factory.mktemp("gains") / "d")) as a:
        yield a, register_and_acquire(a)["biopsy"]


def _start(api: tuple[Api, int], body: dict) -> object:
    a, biopsy = api
    return a.post(f"/api/v1/biopsies/{biopsy}/reposition", role="lims", json=body)


def test_a_refused_step_names_its_fields_in_the_forms_words(api: tuple[Api, int]) -> None:
    problem = assert_problem(_start(api, {"lambda_t": 3, "control_step_s": 1}), 422)
    assert problem["type"].endswith(":unstable-gains")
    detail = problem["detail"]
    assert "lambda_t · control_step_s = 3 x 1 s = 3 >= 1.8" in detail, detail
    assert "· dt" not in detail
    by_field = {e["field"]: e for e in problem["errors"]}
    assert set(by_field) == {"body.lambda_t", "body.control_step_s"}
    gain, step = by_field["body.lambda_t"], by_field["body.control_step_s"]
    assert gain["label"] == "Translation gain λt" and step["label"] == "Control step Δt"
    assert gain["message"].startswith("λt·Δt = 3 x 1 s = 3: must stay below 1.8")
    assert step["message"].startswith("must be below 0.6 s with λt = 3")
    assert "0.333 s is a dead-beat step" in step["message"]


def test_validation_errors_carry_the_forms_label(api: tuple[Api, int]) -> None:
    problem = assert_problem(_start(api, {"lambda_r": 0, "max_iterations": 0, "x": 1}), 422)
    labels = {e["field"]: e.get("label") for e in problem["errors"]}
    assert labels == {
        "body.lambda_r": "Rotation gain λr",
        "body.max_iterations": "Most iterations",
        "body.x": None,
    }, labels


def test_scaled_gains_with_the_default_step_say_they_change_nothing(api: tuple[Api, int]) -> None:
    r = _start(api, {"lambda_t": 0.3, "lambda_r": 0.05, "acquire_followup": False})
    assert r.status_code == 202, r.text
    warnings = r.json()["warnings"]
    assert any(
        "λt·Δt = 1 and λr·Δt = 0.167, the same steps for any gains of this ratio" in w
        and "set Δt (control_step_s)" in w
        for w in warnings
    ), warnings
    assert any("the fast strategy steps dead-beat" in w for w in warnings), warnings
    a, _ = api
    a.post(f"/api/v1/jobs/{r.json()['id']}/stop", role="lims")


def test_a_step_beyond_dead_beat_says_it_overshoots(api: tuple[Api, int]) -> None:
    body = {"strategy": "paper", "control_step_s": 0.5, "acquire_followup": False}
    r = _start(api, body)
    assert r.status_code == 202, r.text
    assert r.json()["warnings"] == [
        "λt·Δt = 1.5: each step overshoots the goal by 50 % of the error (1 is a dead-beat "
        "step, the fastest without overshoot: Δt = 0.333 s for λt = 3)"
    ]
    a, _ = api
    a.post(f"/api/v1/jobs/{r.json()['id']}/stop", role="lims")


def test_the_consoles_defaults_warn_of_nothing(api: tuple[Api, int]) -> None:
    body = {"method": "pca+icp", "strategy": "fast", "lambda_t": 3.0, "lambda_r": 0.52}
    r = _start(api, body | {"acquire_followup": False})
    assert r.status_code == 202, r.text
    assert r.json()["warnings"] == []
    a, _ = api
    a.post(f"/api/v1/jobs/{r.json()['id']}/stop", role="lims")
