"""The fast ICP path (issue 11, point 3) against the full one as its oracle: the same pose
within 0.3 µm and 0.003° on simulated clouds, cold (no previous estimate: the PCA frame and
its flips), held (the steady state: the finest scale straight from the warm start), moved
one loop step since the previous estimate (the coarse scales, each candidate that starts
elsewhere), a sample that lost a part, and the simulated rig's noisy scans."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)

from server.estimation.icp import IcpParams, IcpResult, ReferenceModel, disagreement
from server.estimation.icp_pose import refine_pose
from server.geometry.pca import pca_frame
from server.geometry.transforms import invert_T

MAX_UM, MAX_DEG = 0.3, 0.003


@pytest.fixture(scope="module")
def models() -> dict[str, ReferenceModel]:
    ref = synth.blob_cloud()
    return {
        "fast": ReferenceModel(ref),
        "full": ReferenceModel(ref, params=IcpParams(fast=False)),
    }


def _noisy(P: npt.NDArray[np.float64], seed: int) -> npt.NDArray[np.float64]:
    """The cloud with a 1.5 µm depth noise (the scanner's), so no two scans are alike."""
    out = P.copy()
    out[:, 2] += np.random.default_rng(seed).normal(0.0, 0.0015, len(P))
    return out


def _memory(
    T_prev: npt.NDArray[np.float64],
    prev_cloud: npt.NDArray[np.float64],
    cloud: npt.NDArray[np.float64],
) -> dict[str, npt.NDArray[np.float64]]:
    """The estimator's warm start: the previous estimate, carried by the PCA frame's motion
    ("tracked") and by the centroid's ("shifted"), as ``PoseEstimator._memory``."""
    T_pca_prev = pca_frame(prev_cloud, R_reference=T_prev[:3, :3]).T_oct_sample
    T_pca = pca_frame(cloud, R_reference=T_prev[:3, :3]).T_oct_sample
    shifted = T_prev.copy()
    shifted[:3, 3] += T_pca[:3, 3] - T_pca_prev[:3, 3]
    return {
        "T_pca": T_pca,
        "T_previous": T_prev,
        "T_tracked": T_pca @ invert_T(T_pca_prev) @ T_prev,
        "T_shifted": shifted,
    }


def _both(
    models: dict[str, ReferenceModel], cloud: npt.NDArray[np.float64], **kw: npt.ArrayLike
) -> tuple[dict[str, npt.NDArray[np.float64]], dict[str, IcpResult]]:
    poses, results = {}, {}
    for name, model in models.items():
        poses[name], results[name] = refine_pose(model, cloud, **kw)  # type: ignore[arg-type]
    angle_deg, dist_mm = disagreement(poses["fast"], poses["full"])
    assert dist_mm * 1000.0 < MAX_UM and angle_deg < MAX_DEG, (dist_mm * 1000.0, angle_deg)
    return poses, results


@pytest.mark.parametrize("cut_x_mm", [None, 0.7])
def test_the_fast_path_gives_the_full_paths_pose(
    models: dict[str, ReferenceModel], cut_x_mm: float | None
) -> None:
    rng = np.random.default_rng(5)
    T_ref = models["full"].T_oct_sample
    D = synth.random_motion(rng, max_deg=3.0, max_mm=0.3, about=T_ref[:3, 3])
    first = _noisy(synth.blob_cloud(D, cut_x_mm=cut_x_mm), seed=1)

    # Cold: the PCA frame and its three flips, every one through the coarse scales.
    T_pca = pca_frame(first, R_reference=T_ref[:3, :3]).T_oct_sample
    poses, results = _both(models, first, T_pca=T_pca)
    assert results["fast"].candidates_run == 4
    assert synth.pose_errors(D @ T_ref, poses["full"])[0] < 5.0  # and it is the right pose
    T_prev = poses["full"]

    # Held: another scan of the same pose; the finest scale straight from the warm start
    # (with a part lost, the untracked PCA frame is 20° off the others: both run as before).
    held = _noisy(synth.blob_cloud(D, cut_x_mm=cut_x_mm), seed=2)
    _, results = _both(models, held, **_memory(T_prev, first, held))
    assert results["full"].candidates_run == results["full"].candidates > 1
    if cut_x_mm is None:
        assert results["fast"].candidates_run == 0

    # Moved by a loop step (0.3 mm, 2°) since the previous estimate: the coarse scales, from
    # each candidate that does not start where an earlier one ended.
    step = synth.random_motion(rng, max_deg=2.0, max_mm=0.3, about=D[:3, 3] + T_ref[:3, 3])
    moved = _noisy(synth.blob_cloud(step @ D, cut_x_mm=cut_x_mm), seed=3)
    poses, results = _both(models, moved, **_memory(T_prev, first, moved))
    assert results["fast"].candidates_run >= 1
    assert synth.pose_errors(step @ D @ T_ref, poses["fast"])[0] < 5.0


def test_the_fast_path_on_the_rigs_scans() -> None:
    """The simulated rig (quarter preset, ``rig`` realism: speckle, blur, vibration): the
    pose estimator's own warm starts, held and stepped, give the same poses on both paths."""
    from server.devices.sim.rig import SimulatedRig
    from server.estimation.estimator import PoseEstimator, make_reference
    from server.estimation.segmentation import SegmentationParams
    from server.servo.loop import platform_plane_hint

    rig = SimulatedRig(preset="quarter", sample="fly", seed=3, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    params = SegmentationParams()

    def hint() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        return platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())

    volume = rig.scanner.acquire()
    estimators = {
        name: PoseEstimator(
            method="pca+icp",
            params=params,
            reference=make_reference(
                volume, params=params, platform_plane_hint=hint(), icp_params=icp
            ),
        )
        for name, icp in (("fast", IcpParams()), ("full", IcpParams(fast=False)))
    }
    previous: dict[str, npt.NDArray[np.float64] | None] = dict.fromkeys(estimators)
    for i, step in enumerate([0, 0, 0, 1, -1, 1]):
        if step:
            rig.hexapod.move_relative(
                translation_mm=[0.1 * step, -0.05 * step, 0.0], rotation_deg=[0, 0, step]
            )
        volume = rig.scanner.acquire()
        got = {
            name: est.estimate(volume, platform_plane_hint=hint(), previous_T_oct_sample=prev)
            for (name, est), prev in zip(estimators.items(), previous.values(), strict=True)
        }
        angle_deg, dist_mm = disagreement(got["fast"].T_oct_sample, got["full"].T_oct_sample)
        assert dist_mm * 1000.0 < MAX_UM and angle_deg < MAX_DEG, (i, dist_mm * 1e3, angle_deg)
        previous = {name: e.T_oct_sample for name, e in got.items()}


def test_the_pipeline_bench_reports_compute_per_pattern() -> None:
    """``bench pipeline``'s per-pattern figures: each pattern the fast strategy scans, its
    compute held and stepped against its own acquisition time; the cold estimate apart."""
    from server.bench.pipeline import bench_pipeline

    doc = bench_pipeline(preset="half", method="pca+icp", runs=1)
    names = [p["pattern"] for p in doc["patterns"]]
    # The coarse one (≤ 85 µm pitch), the reference's, a window of it around the sample.
    assert names[:2] == ["half/2", "half"] and names[2].startswith("half@") and len(names) == 3
    assert doc["patterns"][2]["acquisition_s"] < doc["patterns"][1]["acquisition_s"] / 3
    for p in doc["patterns"]:
        assert p["acquisition_s"] > 0 and p["held_ms"] > 0 and p["moving_ms"] > 0
        worst_s = max(p["held_ms"], p["moving_ms"]) / 1000.0
        assert p["pct_of_acquisition"] == pytest.approx(100 * worst_s / p["acquisition_s"], 0.05)
    assert doc["patterns"][0]["acquisition_s"] < doc["patterns"][1]["acquisition_s"] / 3
    assert doc["cold_median_ms"] > 0
