"""A trial file's ``artefacts`` (issue 21) and its unknown keys: a misspelt key is refused in
words naming the trial, the key and the keys allowed (before, it was ignored and the trial
ran something else); the demo JSON records each trial's artefacts as given."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from server.bench.demo import run_demo
from server.bench.trials import load_trials
from server.data import TRIAL_SETS
from server.devices.sim.rig import CalibrationError

TRIAL = {
    "test": 7,
    "sample": "fly",
    "lambda_t": 3,
    "lambda_r": 0.5,
    "initial_pose": [4.2, 4.4, 1.0, 1.0, 0.0, 3.0],
    "reference_pose": [4.0, 4.5, 1.0, 0.0, 0.0, 0.0],
}
GIVEN = {"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}], "cover": {"kind": "dish"}}


def _file(tmp_path: Path, **extra: object) -> Path:
    path = tmp_path / "trials.json"
    path.write_text(json.dumps({"trials": [TRIAL | extra]}))
    return path


@pytest.mark.parametrize("name", sorted(TRIAL_SETS))
def test_the_built_in_trial_files_still_load(name: str) -> None:
    assert load_trials(builtin=name)


def test_an_unknown_trial_key_is_refused_naming_the_trial_the_key_and_the_keys(
    tmp_path: Path,
) -> None:
    with pytest.raises(ValueError, match="not a valid trials file") as info:
        load_trials(_file(tmp_path, artefact=GIVEN))
    message = str(info.value)
    assert "trial 7: unknown key 'artefact'" in message
    assert "the keys are: test, sample," in message and "artefacts" in message


def test_an_unknown_artefacts_key_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a valid trials file") as info:
        load_trials(_file(tmp_path, artefacts={"cover": {"kind": "liquid", "z_mm": 1, "h": 2}}))
    message = str(info.value)
    assert "trials.0.artefacts.cover: unknown key 'h' in the cover" in message
    assert "kind, z_mm, tilt_deg" in message


def test_the_demo_json_records_the_artefacts_as_given(tmp_path: Path) -> None:
    (trial,) = load_trials(_file(tmp_path, artefacts=GIVEN))
    assert trial.artefacts is not None and trial.artefacts.cover is not None
    doc = run_demo(
        trials=[trial],
        methods=["pca"],
        preset="quarter",
        calibration_error=CalibrationError(),
        realism="rig",
        strategy="fast",
    )
    assert doc["trials"][0]["artefacts"] == GIVEN  # as given: the dish's default z_mm not added
    assert "put back with artefacts: " + json.dumps(GIVEN) in doc["methods"]["pca"]["table"]
    with pytest.raises(ValueError, match="trial 7: its artefacts need --realism rig"):
        run_demo(
            trials=[trial],
            methods=["pca"],
            preset="quarter",
            calibration_error=CalibrationError(),
            realism="ideal",
        )


def test_the_random_artefact_trials_stay_within_reach_and_draw_every_family() -> None:
    from server.bench.artefact_soak import random_artefact_trials

    trials = random_artefact_trials(60, seed=3)
    assert [t.test for t in trials] == list(range(1, 61))
    assert random_artefact_trials(60, seed=3) == trials  # the seed says which
    families = set()
    for t in trials:
        ref, init = np.asarray(t.reference()), np.asarray(t.initial_pose)
        assert np.all(np.abs(init[:2] - ref[:2]) <= 2.0) and abs(init[2] - ref[2]) <= 0.3
        assert t.artefacts is not None
        families |= {k for k, v in t.artefacts.model_dump(exclude_none=True).items() if v}
    assert families == {"fixed_lines", "cover", "mirror", "motion"}


def test_the_random_coverslips_clear_the_sample_within_the_range() -> None:
    # The soak drew coverslips 1.8-2.8 mm over the platform, through the 2.4-2.6 mm fly put
    # back: a coverslip is now its clearance over the sample, the sample lowered (reference
    # and put-back alike) where the glass would lie near or above the top of the range.
    from server.bench.artefact_soak import (
        COVERSLIP_CLEARANCE_MM,
        FACE_WITHIN_MM,
        random_artefact_trials,
    )
    from server.bench.trials import trial_sample
    from server.devices.sim import artefact_covers as covers
    from server.devices.sim.rig import SimulatedRig

    rig = SimulatedRig(preset="half", sample="fly", seed=1, realism="rig")
    x_mm, y_mm = rig.scanner.grid_mm
    seen = 0
    for t in random_artefact_trials(120, seed=1):
        cover = None if t.artefacts is None else t.artefacts.cover
        if cover is None or cover.kind != "coverslip":
            continue
        seen += 1
        rig.place_sample_at_pose(t.initial_pose, sample=trial_sample(t.sample, None))
        bodies = rig.bodies_in_oct()
        T_p = bodies[0][1]
        rests = covers.resting_cover(cover, T_oct_platform=T_p, bodies=bodies, x_mm=x_mm, y_mm=y_mm)
        assert rests.top_mm == pytest.approx(cover.top_mm, abs=1e-3)  # clear of the sample
        faces = covers.cover_faces(cover, T_oct_platform=T_p, x_mm=x_mm, y_mm=y_mm)
        assert faces.top_mm.min() >= FACE_WITHIN_MM - 0.01  # within the range, not near its top
        # The clearance as drawn: the glass no higher over the sample than its upper bound.
        lifted = cover.model_copy(update={"z_mm": cover.top_mm - COVERSLIP_CLEARANCE_MM[1] - 0.01})
        assert (
            covers.resting_cover(
                lifted, T_oct_platform=T_p, bodies=bodies, x_mm=x_mm, y_mm=y_mm
            ).top_mm
            > lifted.top_mm
        )
    assert seen >= 5
