"""An unseen coverslip's delay taken off the estimate (``estimation.unseen_layer``): only a
glass seen earlier, at its angle now, and only where the platform's shift agrees with it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.estimation.artefacts import ArtefactReport, Interface
from server.estimation.estimator import PoseEstimate
from server.estimation.quality import PoseQuality
from server.estimation.unseen_layer import AGREES_UM, glass_layer_um, seen_glass, without_layer

GLASS = Interface(
    kind="coverslip",
    depth_mm=0.9,
    tilt_deg=2.5,
    share=1.0,
    refractive_index=1.52,
    thickness_mm=0.15,
    corrected=True,
    normal=(math.sin(math.radians(2.5)), 0.0, math.cos(math.radians(2.5))),
)
NONE = ArtefactReport()


def _turned(deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", deg, degrees=True).as_matrix()
    return T


def test_a_seen_coverslip_predicts_its_delay_at_its_angle_now() -> None:
    glass = seen_glass(ArtefactReport(interfaces=(GLASS,)), np.eye(4))
    assert glass is not None and glass.delay_um == pytest.approx(78.0)
    # the sample turned 5° further about y since: the glass 7.5° off the beam
    expected = 78.0 / math.cos(math.radians(7.5))
    got = glass_layer_um(NONE, expected - 6.0, glass, _turned(5.0))
    assert got == pytest.approx(expected)
    # a shift the glass does not explain, none at all, or a face seen now: nothing taken off
    assert glass_layer_um(NONE, expected + AGREES_UM + 1.0, glass, _turned(5.0)) is None
    assert glass_layer_um(NONE, 20.0, glass, _turned(5.0)) is None
    assert glass_layer_um(NONE, None, glass, _turned(5.0)) is None
    assert glass_layer_um(ArtefactReport(interfaces=(GLASS,)), expected, glass, np.eye(4)) is None
    dish = Interface(kind="dish", depth_mm=2.8, tilt_deg=0.3, share=0.9)
    assert glass_layer_um(ArtefactReport(interfaces=(dish,)), expected, glass, np.eye(4)) is None
    # never seen: its thickness unknown, nothing taken off whatever the platform says
    assert glass_layer_um(NONE, 78.0, None, np.eye(4)) is None
    assert seen_glass(NONE, np.eye(4)) is None
    unknown = Interface(kind="coverslip", depth_mm=0.9, tilt_deg=2.5, share=1.0, corrected=True)
    assert seen_glass(ArtefactReport(interfaces=(unknown,)), np.eye(4)) is None


def test_the_delay_moves_the_pose_the_cloud_and_the_fit_back_along_the_beam() -> None:
    T = _turned(3.0)
    T[:3, 3] = [1.0, 2.0, 1.5]
    P = np.array([[1.0, 2.0, 1.4], [1.2, 2.1, 1.6]])
    fit = np.eye(4)
    fit[:3, 3] = [0.01, 0.0, -0.2]
    estimate = PoseEstimate(
        T_oct_sample=T,
        quality=PoseQuality(
            n_points=2,
            eigenvalues_mm2=np.ones(3),
            eigen_ratios=np.ones(2),
            degenerate=False,
            touches_fov_border=False,
            icp_fitness=1.0,
            icp_rmse_mm=0.001,
        ),
        points_mm=P,
        method="pca+icp",
        timings_s={},
        T_fit_ref_cur=fit,
    )
    out = dataclasses.replace(estimate, **without_layer(estimate, 78.0))
    assert out.quality.unseen_layer_um == 78.0
    np.testing.assert_allclose(out.T_oct_sample[:3, :3], T[:3, :3])
    np.testing.assert_allclose(out.T_oct_sample[:3, 3], T[:3, 3] - [0.0, 0.0, 0.078])
    np.testing.assert_allclose(out.points_mm, P - [0.0, 0.0, 0.078])
    assert out.T_fit_ref_cur is not None  # the same reference points from the moved cloud
    moved = np.c_[out.points_mm, np.ones(2)] @ out.T_fit_ref_cur.T
    np.testing.assert_allclose(moved[:, :3], (np.c_[P, np.ones(2)] @ fit.T)[:, :3])
