"""The match check's coverage (``verify.match_figures``) through the cell grid of the cloud
(``fast.nearest.CellIndex``, issue 27) against its oracle, a KD-tree of it: the same figures
on rig volumes with the simulator's artefacts, near the truth and off it."""

from __future__ import annotations

import numpy as np
import pytest

from server.devices.sim.rig import SimulatedRig
from server.estimation import verify
from server.estimation.estimator import PoseEstimator, make_reference
from server.estimation.fast import nearest
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import make_T
from server.servo.loop import platform_plane_hint

pytestmark = pytest.mark.skipif(not nearest.available, reason="numba is not installed")

ARTEFACTS = (
    {},
    {"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}]},
    {"cover": {"kind": "coverslip", "z_mm": 2.3, "tilt_deg": 1.0}},
    {"cover": {"kind": "liquid", "z_mm": 2.3, "tilt_deg": 1.0}, "mirror": True},
    {"motion": {"vibration_um": 3.0, "settle_um": 8.0}},
)


@pytest.fixture(scope="module")
def scene() -> tuple:
    rig = SimulatedRig(preset="half", sample="fly", seed=2, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    params = SegmentationParams()
    reference = make_reference(rig.scanner.acquire(), params=params, platform_plane_hint=hint)
    return rig, hint, reference, params


@pytest.mark.parametrize("spec", ARTEFACTS, ids=lambda s: ",".join(s) or "none")
def test_the_coverage_through_the_cell_grid_is_the_kd_trees(
    scene: tuple, spec: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig, hint, reference, params = scene
    rig.set_artefacts(spec)
    estimate = PoseEstimator(method="pca+icp", params=params, reference=reference).estimate(
        rig.scanner.acquire(), platform_plane_hint=hint
    )
    off = make_T(np.eye(3), [0.03, -0.02, 0.0])  # 36 µm off: part of the core uncovered
    for T in (estimate.T_oct_sample, off @ estimate.T_oct_sample):
        for pitch_mm in (0.02, 0.08):
            kw = {"T_oct_sample": T, "pitch_mm": pitch_mm}
            fast = verify.match_figures(reference, estimate.points_mm, **kw)
            with monkeypatch.context() as m:
                m.setattr(nearest, "available", False)
                plain = verify.match_figures(reference, estimate.points_mm, **kw)
            assert fast.coverage == plain.coverage, (spec, pitch_mm)
            assert fast.match_share == plain.match_share
            np.testing.assert_array_equal(fast.pose_std, plain.pose_std)
    rig.set_artefacts({})
