"""The finest ICP scale's kernel onto the grid-indexed reference (``icp_fine``) against
Open3D's ``registration_icp``, its oracle: the same correspondences, fitness, residual and
transform (to rounding: Open3D sums over its threads in the order they finish), from near
and far starts, at the finest distance and a coarse one, with points off the grid and none
matched at all; a reference off a grid keeps Open3D."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)

from server.estimation.fast import icp_fine
from server.estimation.fast.icp_fine import LatticeTarget
from server.estimation.icp import IcpParams, ReferenceModel, _reg, disagreement
from server.geometry.transforms import make_T

pytestmark = pytest.mark.skipif(not icp_fine.available, reason="numba missing")


@pytest.fixture(scope="module")
def reference() -> ReferenceModel:
    return ReferenceModel(synth.blob_cloud())


def _open3d(
    reference: ReferenceModel, X: npt.NDArray[np.float64], T0: npt.NDArray[np.float64], dist: float
) -> tuple[npt.NDArray[np.float64], float, float]:
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X))
    est = _reg.TransformationEstimationPointToPlane(_reg.TukeyLoss(k=0.5 * dist))
    crit = _reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=30)
    res = _reg.registration_icp(src, reference.cloud, dist, T0, est, crit)
    return np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)


def _start(angle_deg: float, shift_mm: float) -> npt.NDArray[np.float64]:
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, [shift_mm, -0.5 * shift_mm, 0.3 * shift_mm])


@pytest.mark.parametrize("dist", [0.08, 0.2])
@pytest.mark.parametrize(("angle_deg", "shift_mm"), [(0.0, 0.0), (0.3, 0.01), (2.0, 0.05)])
def test_the_kernel_gives_open3ds_registration(
    reference: ReferenceModel, dist: float, angle_deg: float, shift_mm: float
) -> None:
    target = reference.fine_target
    assert isinstance(target, LatticeTarget)
    rng = np.random.default_rng(int(100 * dist + 10 * angle_deg))
    X = synth.blob_cloud(_start(0.7, 0.02))  # the sample moved: a new scan, re-sampled
    X[:, 2] += rng.normal(0.0, 0.0015, len(X))  # the scanner's depth noise
    T0 = _start(angle_deg, shift_mm)
    T_o3d, fit_o3d, rmse_o3d = _open3d(reference, X, T0, dist)
    T, fit, rmse, _ = target.register(X, T0, dist_mm=dist, iterations=30, tukey_k=0.5 * dist)
    assert 0.5 < fit_o3d <= 1.0
    assert fit == fit_o3d  # the same correspondences
    assert rmse == pytest.approx(rmse_o3d, rel=1e-9, abs=1e-12)
    angle, moved_mm = disagreement(T, T_o3d)
    assert angle < 1e-9 and moved_mm < 1e-10, (angle, moved_mm)


def test_points_off_the_grid_or_out_of_reach_match_nothing(reference: ReferenceModel) -> None:
    target = reference.fine_target
    assert isinstance(target, LatticeTarget)
    X = synth.blob_cloud(_start(0.5, 0.01))
    far = X[:50] + np.array([40.0, -30.0, 0.0])  # beyond the grid's extent
    X = np.vstack([X, far, [[np.nan, 0.0, 0.0]]])
    T0 = np.eye(4)
    T_o3d, fit_o3d, rmse_o3d = _open3d(reference, X[:-1], T0, 0.08)
    T, fit, rmse, _ = target.register(X[:-1], T0, dist_mm=0.08, iterations=30, tukey_k=0.04)
    assert fit == fit_o3d < 1.0
    assert disagreement(T, T_o3d)[0] < 1e-9
    assert rmse == pytest.approx(rmse_o3d, rel=1e-9)
    # Nothing in reach: no step, Open3D's zeros.
    T, fit, rmse, _ = target.register(far, T0, dist_mm=0.08, iterations=30, tukey_k=0.04)
    assert (fit, rmse) == (0.0, 0.0) and np.array_equal(T, T0)
    _, fit, _, _ = target.register(X, T0, dist_mm=0.08, iterations=5, tukey_k=0.04)  # a NaN
    assert 0.5 < fit < 1.0


def test_a_reference_off_a_grid_or_the_full_path_keeps_open3d() -> None:
    P = synth.blob_cloud()
    Q = P.copy()
    Q[-1, 0] += 7e-3  # one point off its node
    assert LatticeTarget.of(Q, P) is None
    assert LatticeTarget.of(np.vstack([P, P[:3]]), np.vstack([P, P[:3]])) is None
    off = ReferenceModel(P + np.random.default_rng(1).normal(0.0, 1e-3, P.shape))
    assert not isinstance(off.fine_target, LatticeTarget)
    full = ReferenceModel(P, params=IcpParams(fast=False))
    assert full.fine_target is full.cloud
