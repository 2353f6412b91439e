"""A sample that breaks through a level liquid's surface (issue 21): the fly immersed to 2 mm
reaches 2.6 mm up the platform, so part of it lies above the water. The surface, facing the
beam, clips the camera and leaves its harmonic ghost at twice its depth. Neither makes it a
glass floor (the sample above it) nor a coverslip (a second parallel face beneath it): it is
a liquid surface, the fly beneath it is found and its depths corrected, the pose matches."""

from __future__ import annotations

import numpy as np

from server.devices.sim.rig import SimulatedRig
from server.estimation.estimator import PoseEstimator, make_reference
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint

#: TABLE II test 4's put-back pose of the fly (the artefacts set's test 7).
POSE = [2.74, 5.8, 0.78, -11.06, 2.43, 17.45]
PARAMS = SegmentationParams()


def test_a_fly_through_a_level_liquid_is_looked_beneath_not_taken_for_a_floor() -> None:
    rig = SimulatedRig(preset="half", sample="fly", seed=0, realism="rig")
    rig.place_sample_at_pose(POSE)
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = make_reference(rig.scanner.acquire(), params=PARAMS, platform_plane_hint=hint)
    estimator = PoseEstimator(method="pca+icp", params=PARAMS, reference=reference)
    clean = estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
    rig.set_artefacts({"cover": {"kind": "liquid", "z_mm": 2.0, "tilt_deg": 0.5}})
    got = estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
    assert got.artefacts is not None
    (face,) = got.artefacts.interfaces
    assert face.kind == "liquid" and face.corrected, face
    share = got.quality.match_share
    assert got.quality.matched and share is not None and share >= 0.9, got.quality
    e = pose_error(got.T_oct_sample, clean.T_oct_sample)
    # Half the voxel pitch of the half grid, and the artefacts set's 0.05°.
    assert np.linalg.norm(e[:3]) < 0.005 and np.linalg.norm(e[3:]) < 0.05, e
