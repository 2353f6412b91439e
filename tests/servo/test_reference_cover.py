"""A reference taken under a cover whose reflection blanks the sample is refused in the
cover's words (found trying the product off its tuned paths: the demo's artefacts touch only
the put-back's session). Before, a level coverslip's reference was refused as "check the
segmentation threshold, or take the reference on a finer grid" (50 points of the fly's ~900)."""

from __future__ import annotations

import pytest

from server.devices.sim.rig import SimulatedRig
from server.estimation.segmentation import SegmentationParams
from server.servo.session import acquire_reference, reference_problem

REFERENCE_POSE = [4.0, 4.5, 1.0, 0.0, 0.0, 5.0]


def _reference_words(cover: dict[str, object] | None) -> str | None:
    rig = SimulatedRig(preset="half", sample="fly", seed=1000, realism="rig")
    rig.place_sample_at_pose(REFERENCE_POSE)
    if cover is not None:
        rig.set_artefacts({"cover": cover})
    acq = acquire_reference(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        params=SegmentationParams(),
    )
    return reference_problem(acq.estimate)


@pytest.mark.parametrize("tilt_deg", [0.0, 0.3])
def test_a_reference_under_a_blanking_coverslip_is_refused_saying_to_tilt_it(
    tilt_deg: float,
) -> None:
    why = _reference_words({"kind": "coverslip", "z_mm": 2.0, "tilt_deg": tilt_deg})
    assert why is not None
    assert "coverslip" in why and "tilt the coverslip" in why
    assert "take the reference again" in why
    assert "segmentation threshold" not in why  # not the segmentation's fault


def test_a_clear_reference_is_not_refused() -> None:
    assert _reference_words(None) is None
