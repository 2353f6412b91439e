"""A put-back scanned in a session far dimmer than its reference's ends "too few points" in
words that name a dim scan beside a sample out of view (found trying the product off its
tuned paths: a session 26 dB dimmer kept 53 of the fly's points where 93 were needed, with
the fly in view, and the words said only "the sample is not in view, or too little of
it")."""

from __future__ import annotations

import pytest

from server.devices.sim.realism import RigRealism
from server.devices.sim.rig import SimulatedRig
from server.estimation.segmentation import SegmentationParams
from server.servo.loop import ServoLoop, ServoParams
from server.servo.observe import acquire
from server.servo.session import build_reference

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_too_few_points_in_a_dim_session_names_the_dim_scan() -> None:
    # A rig whose sessions' levels vary by ±30 dB: seed 1 draws the reference's +9.9 dB
    # bright, the put-back's 26.4 dB dim.
    rig = SimulatedRig(
        preset="half", sample="fly", seed=1, realism="rig", rig_realism=RigRealism(session_db=30.0)
    )
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 0.0, 0.0, 5.0])
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    reference = build_reference(
        scan.volume, method="pca+icp", params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    rig.new_session()
    assert rig.scanner.session is not None and rig.scanner.session.brightness_db < -20.0
    rig.place_sample_at_pose([4.4, 4.2, 1.1, 2.0, -1.0, 12.0])  # in view, 0.5 mm and 7° off
    loop = ServoLoop(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        reference=reference,
        params=ServoParams(lambda_t=3, lambda_r=0.52, strategy="fast", acquire_followup=False),
    )
    result = loop.run()
    assert result.state == "failed" and (result.reason or "").startswith("too few points")
    assert "dimmer" in (result.reason or "") and "light source" in (result.reason or "")
    assert result.replacement is None
