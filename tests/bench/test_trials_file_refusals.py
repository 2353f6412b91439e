"""A trials file that cannot run is refused in words when it is read, before any trial runs
(never a traceback, never an empty run that exits 0)."""

from __future__ import annotations

import json

import pytest

from server.cli import main

_TRIAL = {
    "test": 1,
    "sample": "fly",
    "lambda_t": 3,
    "lambda_r": 0.52,
    "initial_pose": [5.0, 4.0, 0.6, -5.0, 1.0, -4.0],
    "reference_pose": [5.056, 3.8, 0.562, -5.246, 0.86, -4.388],
}


def _demo(tmp_path, trials: list[dict], capsys) -> tuple[int, str]:
    path = tmp_path / "trials.json"
    path.write_text(json.dumps({"trials": trials}))
    code = main(["demo", "--trials-file", str(path), "--preset", "quarter"])
    return code, capsys.readouterr().err


def test_an_empty_trial_list_is_refused(tmp_path, capsys) -> None:
    code, err = _demo(tmp_path, [], capsys)
    assert code == 2 and "no trials" in err


@pytest.mark.parametrize("key", ["sample", "repositioned_sample"])
def test_an_unknown_sample_name_is_refused_naming_the_known_ones(tmp_path, capsys, key) -> None:
    code, err = _demo(tmp_path, [_TRIAL | {key: "frog"}], capsys)
    assert code == 2 and "not a valid trials file" in err
    assert f"trials.0.{key}" in err and "'frog'" in err and "standing-core" in err


def test_a_missing_mesh_file_is_refused_with_where_it_was_looked_for(tmp_path, capsys) -> None:
    code, err = _demo(tmp_path, [_TRIAL | {"sample": "nofile.stl"}], capsys)
    assert code == 2 and "trial 1" in err and "is not a file" in err
    assert str(tmp_path / "nofile.stl") in err


def test_an_unreadable_mesh_file_is_refused_in_words(tmp_path, capsys) -> None:
    (tmp_path / "broken.stl").write_bytes(b"")
    code, err = _demo(tmp_path, [_TRIAL | {"sample": "broken.stl"}], capsys)
    assert code == 2 and "trial 1" in err and "cannot be used" in err and "STL" in err


def test_a_degraded_fly_with_a_space_is_still_a_known_sample(tmp_path, capsys) -> None:
    from server.bench.trials import load_trials

    path = tmp_path / "trials.json"
    path.write_text(json.dumps({"trials": [_TRIAL | {"sample": "degraded fly"}]}))
    assert load_trials(path)[0].samples() == ("fly", "degraded-fly")


def test_a_pose_the_simulator_cannot_place_is_refused(tmp_path, capsys) -> None:
    pose = [40.0, 60.0, 0.6, -5.0, 1.0, -4.0]
    code, err = _demo(tmp_path, [_TRIAL | {"initial_pose": pose}], capsys)
    assert code == 2 and "trials.0.initial_pose" in err and "within ±50 mm" in err


def test_a_test_number_used_twice_is_refused(tmp_path, capsys) -> None:
    code, err = _demo(tmp_path, [_TRIAL, _TRIAL | {"sample": "ant"}], capsys)
    assert code == 2 and "test number [1] used more than once" in err


def test_a_sample_put_back_out_of_view_fails_with_a_remedy() -> None:
    """Put back 35 mm off, out of the field: the job fails on its first scan and says what to
    do (it said "sample lost?")."""
    from server.bench.demo import run_trial
    from server.bench.trials import Trial

    trial = Trial.model_validate(_TRIAL | {"initial_pose": [40.0, 4.0, 0.6, -5.0, 1.0, -4.0]})
    r = run_trial(trial, preset="half", realism="rig", strategy="fast")
    assert r.state == "failed" and r.iterations == 0
    assert "not in view" in r.reason and "put it back" in r.reason


def test_a_reference_with_too_few_points_names_the_finer_grid() -> None:
    """At the quarter grid a core's or the fly's reference in the middle of the field segments
    0-189 points (under 200) where the half grid has plenty: the remedy names the grid."""
    from server.servo.session import MIN_REFERENCE_POINTS, too_few_points

    why = too_few_points(MIN_REFERENCE_POINTS - 1)
    assert why is not None and "finer grid" in why
    assert too_few_points(MIN_REFERENCE_POINTS) is None
