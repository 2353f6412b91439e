"""A cover that buries the sample without clipping the camera ends "too few points" in the
cover's words, not "the sample is not in view" (the artefacts set's ant under a coverslip
resting on it at 0.26 mm depth, near the top of the range: nothing found beneath the glass in
all of its A-scans, none clipped, so no tilt remedy, and the words sent the person to put a
sample back that was in view)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest

from server.bench.demo import run_trial
from server.bench.trials import Trial
from server.devices.sim.artefacts import Artefacts
from server.estimation.artefacts import NEAR_TOP_MM, ArtefactReport, Interface
from server.servo.cover_tilt import buried_words, clipping_cover_tilt, cover_tilt

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _glass(**kw: Any) -> Interface:
    base: dict[str, Any] = dict(
        kind="coverslip",
        depth_mm=0.26,
        tilt_deg=0.4,
        share=1.0,
        refractive_index=1.52,
        thickness_mm=0.15,
        corrected=True,
        saturated=0.0,
        blanked=1.0,
    )
    return Interface(**(base | kw))


def _estimate(*interfaces: Interface) -> Any:
    return SimpleNamespace(artefacts=ArtefactReport(interfaces=tuple(interfaces)))


def test_a_cover_burying_the_sample_near_the_top_says_to_lower_it_or_lift_the_glass() -> None:
    est = _estimate(_glass())
    assert cover_tilt(est) is None  # nothing clipped: no reflection to tilt off the fibre
    words = buried_words(est) or ""
    assert "0.26 mm depth" in words and f"within {NEAR_TOP_MM:.2f} mm of the top" in words
    assert "lower the sample" in words and "lift the coverslip off" in words
    assert "not in view" not in words


def test_a_cover_burying_the_sample_deeper_says_to_lift_or_tilt_it() -> None:
    words = buried_words(_estimate(_glass(depth_mm=0.9, saturated=0.2, blanked=0.8))) or ""
    assert "0.90 mm depth" in words and "top of the depth range" not in words
    assert "lift the coverslip off" in words and "tilt the coverslip by 2-3°" in words


def test_no_buried_words_where_the_cover_clips_or_leaves_the_sample_seen() -> None:
    clipped = _estimate(_glass(saturated=0.9))  # the tilt remedy's case
    assert cover_tilt(clipped) is not None and buried_words(clipped) is None
    assert buried_words(_estimate(_glass(blanked=0.2))) is None
    dish = Interface(kind="dish", depth_mm=2.8, tilt_deg=0.0, share=1.0)
    assert buried_words(_estimate(dish)) is None
    assert buried_words(SimpleNamespace(artefacts=None)) is None


@pytest.mark.slow
def test_the_ant_under_glass_resting_on_it_near_the_top_fails_in_the_covers_words() -> None:
    # The artefacts set's test 5 as first written: a level coverslip given 2.2 mm over the
    # platform, through the ant put back tilted (2.59 mm tall there); the simulator rests it
    # on the ant, its face 0.26 mm deep.
    trial = Trial(
        test=5,
        sample="ant",
        lambda_t=3,
        lambda_r=0.52,
        initial_pose=[5.13, 3.54, 0.91, 6.95, 11.8, -12.55],
        reference_pose=[5.628, 3.29, 1.726, 5.714, -1.931, -16.595],
        artefacts=Artefacts.model_validate(
            {"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 0.0}}
        ),
    )
    r = run_trial(trial, preset="full", strategy="fast", method="pca+icp", realism="rig")
    assert r.state == "failed" and r.reason.startswith("too few points")
    head = r.reason.split("; the last scan showed")[0]
    assert "not in view" not in head
    assert "lower the sample" in head and "lift the coverslip off" in head


def test_a_cover_clipping_the_camera_gets_the_tilt_where_its_scans_were_not_used() -> None:
    # The fly under a coverslip 0.9° off the beam (the artefacts set's test 13 in some runs):
    # every A-scan beneath it clipped, 26 % blank (too few to end the job by itself), three
    # scans matching nothing; the end's remedy: tilt the cover.
    est = _estimate(_glass(depth_mm=1.04, tilt_deg=0.9, saturated=1.0, blanked=0.26))
    assert cover_tilt(est) is None
    tilt = clipping_cover_tilt(est)
    assert tilt is not None and tilt.kind == "tilt_cover" and tilt.tilt_deg == 2.5
    assert "clips the camera in 100 %" in tilt.why and "tilt the coverslip by 2-3°" in tilt.words()
    assert clipping_cover_tilt(_estimate(_glass(saturated=0.2, blanked=0.26))) is None
