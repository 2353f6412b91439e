"""The ICP stage's steady-state savings (issue 11 point 3) against their oracles: the current
cloud's steepness from its A-scan grid (``icp_normals``) keeps the points Open3D's normals
keep, and gives the same pose; the scale fit's shorter iteration cap reports the scale of
the longer one within 0.05 %."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)

from server.estimation import icp_normals
from server.estimation.icp import IcpParams, ReferenceModel, SourceClouds, disagreement
from server.estimation.icp_pose import refine_pose
from server.estimation.icp_scale import ScaleFitParams, fit_similarity
from server.geometry.transforms import make_T

pytestmark = pytest.mark.skipif(not icp_normals.available, reason="the grid path needs numba")

_OPEN3D = IcpParams(source_normals="open3d")


def _open3d_cos(points_mm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    from server.estimation.icp import _cloud, _with_normals

    pc = _with_normals(_cloud(points_mm, voxel_mm=0.0), _OPEN3D)
    return np.abs(np.asarray(pc.normals)[:, 2])


def _height_map(seed: int, *, pitch_mm: float) -> npt.NDArray[np.float64]:
    """A rough height map with holes, a cliff and isolated points on a regular grid, in the
    row-major order the segmentation gives."""
    rng = np.random.default_rng(seed)
    x = 1.3 + pitch_mm * np.arange(60)
    y = -0.7 + pitch_mm * np.arange(45)
    X, Y = np.meshgrid(x, y, indexing="ij")
    Z = 0.5 * np.sin(3.0 * X) * np.cos(2.0 * Y) + 0.08 * (x[30] < X)  # an 80 µm step
    Z += rng.normal(0.0, 0.002, Z.shape)
    keep = rng.random(Z.shape) > 0.15
    keep[20:24, 10:30] = False
    keep[40:, :] &= rng.random((20, 45)) > 0.8  # sparse: neighbourhoods of one or two
    return np.column_stack([X[keep], Y[keep], Z[keep]])


@pytest.mark.parametrize(("seed", "pitch_mm"), [(0, 0.02), (1, 0.04), (2, 0.08)])
def test_the_grids_normals_keep_open3ds_points(seed: int, pitch_mm: float) -> None:
    P = _height_map(seed, pitch_mm=pitch_mm)
    ours = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30)
    assert ours is not None
    theirs = _open3d_cos(P)
    limit = math.cos(math.radians(_OPEN3D.max_incidence_deg))
    assert np.array_equal(ours >= limit, theirs >= limit)
    # Same neighbours, same covariance: the same normal but where a tie in distance picks
    # another neighbour (rare) or a closed form differs in its last digits.
    assert np.mean(np.abs(ours - theirs) < 1e-6) > 0.95
    assert 0.05 < np.mean(ours < limit) < 0.5  # the test has steep points to drop
    one = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30, workers=1)
    assert one is not None and np.array_equal(one, ours)  # threads change nothing


def test_the_caller_takes_the_parts_the_pools_busy_threads_do_not() -> None:
    """The caller's thread works through the parts beside the pool's (issue 27): with every
    thread of the pool busy, the answer comes all the same, before any of them is free (the
    caller waited for the pool's threads before), and it is the one thread's."""
    import threading

    from server.estimation.threads import shared_pool

    x, y = np.meshgrid(0.02 * np.arange(80), 0.02 * np.arange(60), indexing="ij")
    z = 0.3 * np.sin(4.0 * x) * np.cos(3.0 * y)
    z += np.random.default_rng(4).normal(0.0, 0.002, z.shape)
    P = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    assert len(P) >= 2 * icp_normals._MIN_PARALLEL
    pool = shared_pool(2)
    size = pool._max_workers
    started, release = threading.Barrier(size + 1), threading.Event()
    done: list[int] = []

    def busy() -> None:
        started.wait()
        release.wait(30.0)
        done.append(1)

    blockers = [pool.submit(busy) for _ in range(size)]
    try:
        started.wait(10.0)  # every thread of the pool is in ``busy``
        got = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30, workers=2)
        assert not done  # it did not wait for them
    finally:
        release.set()
        for f in blockers:
            f.result()
    # Computed again, on one thread (not the last call's answer kept: ``incidence_cos``).
    one = icp_normals._incidence_cos(P, radius_mm=0.15, max_nn=30, workers=1, at=None)
    assert got is not None and one is not None and np.array_equal(got, one)


def test_a_cloud_off_a_grid_falls_back_to_open3d() -> None:
    P = _height_map(3, pitch_mm=0.02)
    rng = np.random.default_rng(3)
    off = P + np.column_stack([rng.normal(0.0, 0.003, (len(P), 2)), np.zeros(len(P))])
    assert icp_normals.incidence_cos(off, radius_mm=0.15, max_nn=30) is None
    assert icp_normals.incidence_cos(np.vstack([P, P[:5]]), radius_mm=0.15, max_nn=30) is None
    grid, o3d_ = SourceClouds.of(off, IcpParams()), SourceClouds.of(off, _OPEN3D)
    assert np.array_equal(np.asarray(grid.fine.points), np.asarray(o3d_.fine.points))


def _noisy(P: npt.NDArray[np.float64], seed: int) -> npt.NDArray[np.float64]:
    out = P.copy()
    out[:, 2] += np.random.default_rng(seed).normal(0.0, 0.0015, len(P))
    return out


def test_the_same_kept_points_and_pose_as_with_open3ds_normals() -> None:
    ref = synth.blob_cloud()
    models = {"grid": ReferenceModel(ref), "open3d": ReferenceModel(ref, params=_OPEN3D)}
    rng = np.random.default_rng(7)
    T_ref = models["grid"].T_oct_sample
    D = synth.random_motion(rng, max_deg=2.0, max_mm=0.2, about=T_ref[:3, 3])
    for seed, cut in ((1, None), (2, 0.7)):
        cur = _noisy(synth.blob_cloud(D, cut_x_mm=cut), seed)
        kept = {
            k: np.asarray(SourceClouds.of(cur, m.params).fine.points) for k, m in models.items()
        }
        assert np.array_equal(kept["grid"], kept["open3d"])
        assert len(kept["grid"]) < len(cur)  # the filter dropped the steep rim
        poses = {
            k: refine_pose(m, cur, T_pca=D @ T_ref, T_previous=D @ T_ref)[0]
            for k, m in models.items()
        }
        angle_deg, dist_mm = disagreement(poses["grid"], poses["open3d"])
        assert angle_deg < 1e-6 and dist_mm < 1e-7, (angle_deg, dist_mm)


_T_MESH = synth.T_OP_CLOUD @ synth._T_PS_CLOUD
_CENTRE = np.asarray(synth._BLOB.get_center())


@pytest.mark.parametrize("pct", [0.0, -3.0, -5.0])
def test_the_scale_fits_cap_reports_the_longer_fits_scale(pct: float) -> None:
    """8 iterations (the default) against 15 (the former cap) on a noisy, moved, shrunk blob
    from its rigid fit: the same size change within 0.05 % and the same overlap."""
    ref = ReferenceModel(synth.blob_cloud())
    D = synth.random_motion(np.random.default_rng(11), max_deg=2, max_mm=0.1, about=_CENTRE)
    f = 1.0 + pct / 100.0
    S = make_T(np.eye(3) * f, _CENTRE - f * _CENTRE)
    cur = _noisy(synth.blob_cloud(D @ _T_MESH @ S @ np.linalg.inv(_T_MESH)), seed=4)
    X = np.asarray(SourceClouds.of(cur, ref.params).coarse.points)
    T_start = ref.T_oct_sample @ np.linalg.inv(D @ ref.T_oct_sample)
    fits = {
        k: fit_similarity(
            np.asarray(ref.cloud_coarse.points),
            np.asarray(ref.cloud_coarse.normals),
            ref.kdtree,
            X,
            T_init=T_start,
            params=ScaleFitParams(max_iterations=k),
        )
        for k in (ScaleFitParams().max_iterations, 15)
    }
    short, long = fits[8], fits[15]
    assert short.scale_change_pct == pytest.approx(long.scale_change_pct, abs=0.05)
    assert long.scale_change_pct == pytest.approx(pct, abs=0.3)  # and it measures the size
    assert short.overlap_fraction == pytest.approx(long.overlap_fraction, abs=0.01)


def test_the_finest_scale_stops_once_periodic_at_the_phase_it_would_end_on() -> None:
    """The simulated rig's scans (quarter preset, ``rig`` realism), held: the finest scale
    from the warm start ends in a cycle of a few iterations (a point flickering in and out of
    its match) that Open3D's criteria never stop; stopped once periodic
    (``icp_run._periodic``) it gives the 50th iteration's transform, not a neighbouring phase
    of the cycle."""
    from server.devices.sim.rig import SimulatedRig
    from server.estimation.estimator import PoseEstimator, make_reference
    from server.estimation.fast.icp_fine import LatticeTarget
    from server.estimation.icp_pose import initialisations
    from server.estimation.icp_run import icp_call, icp_scales
    from server.estimation.icp_tukey import tukey_rule
    from server.estimation.segmentation import SegmentationParams
    from server.servo.loop import platform_plane_hint

    # A session whose still scans end the finest scale in a cycle (with the bulk fixed to the
    # material, most still scans now reach a fixed point instead: seeds 0, 1, 3, 4).
    rig = SimulatedRig(preset="quarter", sample="fly", seed=2, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    params = SegmentationParams()
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = make_reference(rig.scanner.acquire(), params=params, platform_plane_hint=hint)
    p = reference.params
    single = IcpParams(cycle_chunk=0)
    estimator = PoseEstimator(method="pca+icp", params=params, reference=reference)
    previous = None
    cycles = 0
    dist, iters = p.max_correspondence_mm[-1], p.max_iterations[-1]
    assert isinstance(reference.fine_target, LatticeTarget)
    for _ in range(6):
        e = estimator.estimate(
            rig.scanner.acquire(), platform_plane_hint=hint, previous_T_oct_sample=previous
        )
        if previous is not None:
            src = SourceClouds.of(e.points_mm, p)
            assert e.T_oct_pca is not None
            T0 = initialisations(reference, T_pca=e.T_oct_pca, T_previous=previous)[0][1]
            ends = []
            # Open3D's cloud, and the fast path's kernel onto the grid (``icp_fine``).
            for target in (reference.cloud, reference.fine_target):
                T_one, _, _ = icp_scales(target, src.fine, T0, [(dist, iters)], single)
                T_cut, _, _ = icp_scales(target, src.fine, T0, [(dist, iters)], p)
                angle_deg, moved_mm = disagreement(T_one, T_cut)
                assert angle_deg < 1e-5 and moved_mm < 1e-5, (angle_deg, moved_mm)
                ends.append(T_cut)
            angle_deg, moved_mm = disagreement(*ends)  # the kernel: Open3D's, to rounding
            assert angle_deg < 1e-9 and moved_mm < 1e-10, (angle_deg, moved_mm)
            rule = tukey_rule(len(src.fine.points), dist, p)
            T_before, _, _, _ = icp_call(reference.cloud, src.fine, T0, dist, iters - 1, rule, p)
            cycles += disagreement(T_before, T_one)[0] > 1e-4  # a cycle, not a fixed point
        previous = e.T_oct_sample
    assert cycles >= 1  # the test saw a cycle's phase matter
