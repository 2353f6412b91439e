"""A scan that samples the surface between the reference's A-scans (issues 9 and 11): the
finest ICP scale's Tukey k (``IcpParams.fine_tukey_mm``) keeps the matches that sit off the
surface there (creases, edges, speckle outliers: 2-30 µm, to one side) from pulling the pose
along its weakest direction, and widens for a deformed sample's spread. The ant, whose
nearly round segments leave its roll to its legs and their junctions, is the sample that
shows it: with k at 40 µm, as the coarse scales have it, its roll came out 0.13° rms off
over placements near the reference on ideal data, 0.19° at ``rig``."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
import open3d as o3d
import pytest

from server.bench.demo import load_trials, trial_rig
from server.estimation.fast.icp_fine import LatticeTarget
from server.geometry.transforms import pose_error, pose_to_T
from server.servo.loop import platform_plane_hint


@functools.cache
def _ant(realism: str) -> Any:
    """Test 8's ant (full preset) with its reference taken; cached: the reference's scan is
    the slow part, and every test below places the sample anew before it scans."""
    trial = next(t for t in load_trials(builtin="paper") if t.test == 8)
    return trial_rig(trial, method="pca+icp", preset="full", seed=0, realism=realism)


def _estimate_error(setup: Any, T_oct_sample: np.ndarray, **icp: Any) -> np.ndarray:
    """Estimated minus true error (t mm x3, θu deg x3) of one scan of the sample placed at
    ``T_oct_sample``, the finest scale's parameters changed by ``icp`` for it."""
    rig, estimator = setup.rig, setup.reference.estimator
    params = estimator.reference.params
    estimator.reference.params = dataclasses.replace(params, **icp)
    try:
        rig.place_sample(T_oct_sample=T_oct_sample)
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
    finally:
        estimator.reference.params = params
    measured = pose_error(setup.reference.T_oct_sample, est.T_oct_sample)
    return measured - pose_error(setup.T_ref_true, rig.true_T_oct_sample())


def _near_placements(setup: Any, n: int) -> list[np.ndarray]:
    """``n`` placements within 20 µm and ~0.15° per axis of the reference's (the last scans
    of a repositioning: none on the reference's grid), the same for every call."""
    rng = np.random.default_rng(5)
    out = []
    for _ in range(n):
        T = setup.T_ref_true.copy()
        T[:3, 3] += rng.uniform(-0.02, 0.02, 3)
        T[:3, :3] = pose_to_T(np.r_[0.0, 0.0, 0.0, rng.normal(0.0, 0.15, 3)])[:3, :3] @ T[:3, :3]
        out.append(T)
    return out


def _rms(errors: list[np.ndarray]) -> np.ndarray:
    return np.sqrt(np.mean(np.square(errors), axis=0))


def test_scans_off_the_references_grid_keep_the_ants_roll() -> None:
    """Ideal data (no noise: the sampling alone), 8 placements near the reference: the roll's
    rms error under 0.07° (0.05° measured), at most two thirds of what the coarse scales' k
    gives at the finest scale (0.13° measured over 12); translation within 1 µm rms."""
    setup = _ant("ideal")
    placements = _near_placements(setup, 8)
    ours = _rms([_estimate_error(setup, T) for T in placements])
    wide = _rms([_estimate_error(setup, T, fine_tukey_mm=0.04) for T in placements])
    print("roll rms °: ours", ours[3], "k 40 µm", wide[3])
    assert ours[3] < 0.07 and ours[3] < 2.0 / 3.0 * wide[3], (ours, wide)
    assert ours[:3].max() < 1e-3 and ours[4:].max() < 0.04, ours


def test_the_ants_roll_at_rig_realism_over_placements_near_its_reference() -> None:
    """``rig`` realism, 12 placements near the reference: the roll's rms error under 0.08°
    (0.057° measured, where k at 40 µm gave 0.19°); the other axes' under 0.04°, the
    translation's under 2 µm."""
    setup = _ant("rig")
    rms = _rms([_estimate_error(setup, T) for T in _near_placements(setup, 12)])
    print("rms t µm", rms[:3] * 1000, "θu °", rms[3:])
    assert rms[3] < 0.08 and rms[4:].max() < 0.04, rms
    assert rms[:3].max() < 2e-3, rms


def test_a_deformed_samples_finest_scale_widens_its_kernel() -> None:
    """Tukey's k at the finest scale follows the spread of its residuals: at the floor for
    residuals of a micrometre, wider (to the coarse rule at most) for a deformed sample's,
    whose 10 µm k fitted the part that moved least; the fast path's kernel reads the same k
    off its first matching as the full path's KD-tree does."""
    from server.estimation.icp import IcpParams
    from server.estimation.icp_run import icp_call
    from server.estimation.icp_tukey import Tukey, tukey_rule

    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(60) * 0.02, np.arange(50) * 0.02, indexing="ij")
    Q = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q))
    target.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, -1.0], (len(Q), 1)))
    lattice = LatticeTarget.of(Q, np.asarray(target.normals))
    p = IcpParams()
    for sigma_mm, expected in [(0.001, p.fine_tukey_mm), (0.006, 4.685 * 0.006), (0.05, 0.04)]:
        X = Q + np.column_stack([np.zeros((len(Q), 2)), rng.normal(0.0, sigma_mm, len(Q))])
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X))
        rule = tukey_rule(len(Q), 0.08, p)
        k = icp_call(target, source, np.eye(4), 0.08, 1, rule, p)[3]
        assert k == pytest.approx(expected, rel=0.12), (sigma_mm, k)
        if lattice is not None:  # numba present: the fast path's kernel
            assert icp_call(lattice, source, np.eye(4), 0.08, 1, rule, p)[3] == pytest.approx(k)
    assert tukey_rule(len(Q), 0.2, p) == Tukey(0.5 * 0.2)  # a coarse scale: fixed
