"""A put-back read beyond the robot's reach from a scan whose sample a cover's reflection
blanks ends with the cover's remedy, never a re-mount by the blanked pose (found trying the
product off its tuned paths: the fly put back 0.5 mm and 7° off its reference under a
coverslip 1° off level read "tilted 175° from its reference", and the job asked a person to
turn it over; the demo's simulated operator did, twice, and left it 171° off)."""

from __future__ import annotations

import math

import pytest

from server.bench.trial_rig import trial_rig
from server.bench.trials import Trial
from server.geometry.transforms import pose_error
from server.servo.loop import ServoParams

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_a_blanked_scan_beyond_reach_asks_for_the_cover_not_a_re_mount() -> None:
    trial = Trial(
        test=1,
        sample="fly",
        lambda_t=3,
        lambda_r=0.52,
        reference_pose=[4.0, 4.5, 1.0, 0.0, 0.0, 5.0],
        initial_pose=[4.4, 4.2, 1.1, 2.0, -1.0, 12.0],
        artefacts={"cover": {"kind": "coverslip", "z_mm": 2.0, "tilt_deg": 1.0}},
    )
    setup = trial_rig(trial, preset="half", realism="rig", seed=1)
    params = ServoParams(
        lambda_t=3, lambda_r=0.52, strategy="fast", method="pca+icp", acquire_followup=False
    )
    result = setup.loop(params).run()
    error = pose_error(setup.T_ref_true, setup.rig.true_T_oct_sample())
    true_deg = math.hypot(*error[3:])  # θu, deg
    assert true_deg < 10.0  # the sample is 7° off, within the robot's reach
    assert result.state == "failed"
    assert result.replacement is None  # no re-mount by a pose read from a blanked sample
    assert result.cover_tilt is not None and result.cover_tilt.kind == "tilt_cover"
    assert "tilt the coverslip" in (result.reason or "")
    assert "re-mount it by hand" not in (result.reason or "")
