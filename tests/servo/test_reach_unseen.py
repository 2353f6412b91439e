"""A put-back read beyond the robot's reach from a scan that sees too little of its reference
again gets no hand remedy: its pose is no turn to ask of a person (found trying the product
off its tuned paths: the fly put back upside down read "tilted 49° from its reference", and
the job asked a person to turn it 144° and re-seat it; after that the job blamed the table's
vibration; in a session 24 dB dimmer the fly put back 7° off read "tilted 178°", and the
demo's operator turned it over)."""

from __future__ import annotations

import pytest

from server.bench.trial_rig import trial_rig
from server.bench.trials import Trial
from server.servo.loop import ServoParams
from server.servo.reach_words import HAND_MIN_SEEN, RESEAT_MIN_MATCHED
from server.servo.records import ServoResult

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_an_upside_down_put_back_is_no_re_mount_by_its_reading() -> None:
    trial = Trial(
        test=1,
        sample="fly",
        lambda_t=3,
        lambda_r=0.52,
        reference_pose=[4.0, 4.5, 1.0, 0.0, 0.0, 5.0],
        initial_pose=[4.0, 4.5, 1.0, 180.0, 0.0, 5.0],  # on its back
    )
    setup = trial_rig(trial, preset="half", realism="rig", seed=0)
    params = ServoParams(
        lambda_t=3, lambda_r=0.52, strategy="fast", method="pca+icp", acquire_followup=False
    )
    result = setup.loop(params).run()
    assert result.state == "failed"
    assert result.replacement is None
    reason = result.reason or ""
    assert "re-mount it by hand" not in reason and "right side up" in reason
    seen = result.final_estimate.quality.matched_reference_fraction
    assert seen is not None and seen < HAND_MIN_SEEN


def _first_run(sample: str, initial_pose: list[float]) -> ServoResult:
    trial = Trial(
        test=1,
        sample=sample,
        lambda_t=3,
        lambda_r=0.52,
        reference_pose=[4.0, 4.5, 1.0, 0.0, 0.0, 5.0],
        initial_pose=initial_pose,
    )
    setup = trial_rig(trial, preset="half", realism="rig", seed=0)
    params = ServoParams(
        lambda_t=3, lambda_r=0.52, strategy="fast", method="pca+icp", acquire_followup=False
    )
    return setup.loop(params).run()


@pytest.mark.parametrize("sample", ["ant", "branch"])
def test_a_turned_over_sample_read_as_tilted_is_not_re_seated(sample: str) -> None:
    # An outside tester's case: the ant on its back read "tilted 28°" (80 % of its reference
    # found again), and a person was asked to re-seat it twice before the job failed; the
    # branch on its back read "turn it 171° and re-seat it, tilted 16°" (81 %).
    result = _first_run(sample, [4.0, 4.5, 1.0, 180.0, 0.0, 5.0])
    assert result.state == "failed"
    reason = result.reason or ""
    assert result.replacement is None, reason
    assert "re-mount it by hand" not in reason and "right side up" in reason, reason


def test_a_sample_truly_tilted_beyond_reach_is_still_asked_to_be_re_seated() -> None:
    # The ant tilted 28° on its mount finds 93 % of its reference again: its reading is one to
    # re-seat it by (and it converges after that, ``tests/bench``' turned runs).
    result = _first_run("ant", [4.0, 4.5, 1.0, 28.0, 0.0, 5.0])
    hand = result.replacement
    assert hand is not None and hand.asks_to_reseat(), result.reason
    seen = result.final_estimate.quality.matched_reference_fraction
    assert seen is not None and seen >= RESEAT_MIN_MATCHED
