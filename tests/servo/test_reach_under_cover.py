"""A put-back read beyond the robot's reach from a scan whose sample a cover's reflection
blanks ends with the cover's remedy, never a re-mount by the blanked pose (found trying the
product off its tuned paths: the fly put back 0.5 mm and 7° off its reference under a
coverslip 1° off level read "tilted 175° from its reference", and the job asked a person to
turn it over; the demo's simulated operator did, twice, and left it 171° off). That scene
gave the glass 2.0 mm over the platform, 0.2 mm into the fly: the simulator now rests such
glass on the sample (``artefact_covers.resting_cover``), and there it no longer blanks it, so
the rule is checked on a blanked estimate's stand-in, and the scene as the simulator now
makes it is checked to end honestly."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from kits.near_trial import near_trial, run_near

from server.estimation.artefacts import ArtefactReport, Interface
from server.geometry.transforms import pose_error
from server.servo.ending import command_end
from server.servo.reach import Replacement

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_a_blanked_scan_beyond_reach_asks_for_the_cover_not_a_re_mount() -> None:
    glass = Interface(
        kind="coverslip",
        depth_mm=0.75,
        tilt_deg=0.7,
        share=1.0,
        refractive_index=1.52,
        thickness_mm=0.15,
        corrected=True,
        saturated=0.9,
        blanked=0.95,
    )
    hand = Replacement.from_error(
        np.array([0.4, -0.3, 0.1, 175.0, 2.0, -7.0]), why="the hexapod's tilt beyond its 20°"
    )
    seen: Any = SimpleNamespace(
        estimate=SimpleNamespace(artefacts=ArtefactReport(interfaces=(glass,)))
    )
    command: Any = SimpleNamespace(out_of_reach=hand)
    run: Any = SimpleNamespace()  # the out-of-reach end reads nothing of the run
    end = command_end(run, seen, command, method="pca+icp")
    assert end is not None and end.state == "failed"
    assert end.replacement is None  # no re-mount by a pose read from a blanked sample
    assert end.cover_tilt is not None and end.cover_tilt.kind == "tilt_cover"
    assert "tilt the coverslip" in end.reason and "re-mount it by hand" not in end.reason


def test_the_fly_under_glass_resting_on_it_ends_honestly() -> None:
    trial = near_trial(
        sample="fly", artefacts={"cover": {"kind": "coverslip", "z_mm": 2.0, "tilt_deg": 1.0}}
    )
    setup, result = run_near(trial, seed=1)
    error = pose_error(setup.T_ref_true, setup.rig.true_T_oct_sample())
    true_deg = math.hypot(*error[3:])  # θu, deg
    assert true_deg < 10.0  # the sample is 7° off, within the robot's reach
    assert result.replacement is None  # no re-mount
    if result.state == "converged":  # within 3x the tolerance of the truth
        assert 1000 * math.hypot(*error[:3]) <= 15.0 and true_deg <= 0.15, error
    else:
        assert result.state in ("failed", "settled") and "re-mount it by hand" not in (
            result.reason or ""
        )
