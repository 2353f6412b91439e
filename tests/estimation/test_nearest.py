"""``nearest.CellIndex`` against ``cKDTree``, its oracle: the same nearest point and distance
within the bound (none beyond it), on a voxel-downsampled surface and on scattered points,
for queries on, near and far off the cloud; and the scale fit through it unchanged."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)
from scipy.spatial import cKDTree

from server.estimation.fast import nearest
from server.estimation.fast.nearest import CellIndex
from server.estimation.icp import ReferenceModel, SourceClouds
from server.estimation.icp_scale import ScaleFitParams, fit_similarity

pytestmark = pytest.mark.skipif(not nearest.available, reason="numba missing")


@pytest.mark.parametrize("cloud", ["surface", "scattered"])
@pytest.mark.parametrize("bound", [0.01, 0.05, 0.2, 3.0])
def test_the_same_answers_as_ckdtree(cloud: str, bound: float) -> None:
    rng = np.random.default_rng(7)
    if cloud == "surface":
        ref = ReferenceModel(synth.blob_cloud())
        P = np.asarray(ref.cloud_coarse.points)
    else:
        P = rng.uniform(-1.0, 1.0, (500, 3)) * [2.0, 1.0, 0.3]
    Y = np.vstack(
        [
            P + rng.normal(0.0, 0.02, P.shape),  # near the cloud
            rng.uniform(-3.0, 3.0, (300, 3)),  # anywhere around it
            [[1e6, 0.0, 0.0], [-50.0, 20.0, 4.0]],  # far off it
        ]
    )
    d_kd, j_kd = cKDTree(P).query(Y, k=1, distance_upper_bound=bound)
    for index in (CellIndex(P, 0.05), CellIndex(P, 0.035, columns=True)):
        d, j = index.query(Y, k=1, distance_upper_bound=bound)
        assert np.array_equal(j, j_kd)
        assert np.array_equal(np.isfinite(d), np.isfinite(d_kd))
        ok = np.isfinite(d)
        assert np.allclose(d[ok], d_kd[ok], rtol=1e-15, atol=0.0)
        assert 0 < ok.sum() < len(Y) or bound == 3.0


def test_a_wide_cloud_gets_larger_cells() -> None:
    P = np.array([[0.0, 0.0, 0.0], [100.0, 100.0, 100.0], [50.0, 50.0, 50.0]])
    index = CellIndex(P, 0.001)
    assert index.cell_mm > 0.001 and int(np.prod(index.dims)) <= nearest._MAX_CELLS
    d, j = index.query([[49.0, 50.0, 50.0]], distance_upper_bound=2.0)
    assert j[0] == 2 and d[0] == pytest.approx(1.0)


class _Plain:
    """A ``CellIndex`` that is none: the fits run their Python loops on its answers."""

    def __init__(self, index: CellIndex) -> None:
        self.index, self.data = index, index.data

    def query(self, *args: Any, **kwargs: Any) -> Any:
        return self.index.query(*args, **kwargs)


def test_the_scale_fit_through_it_is_unchanged() -> None:
    ref = ReferenceModel(synth.blob_cloud())
    assert isinstance(ref.coarse_index, CellIndex)
    a = np.radians(0.5)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    cur = synth.blob_cloud(T) * 0.98  # shrunk by 2 %, turned
    src = SourceClouds.of(cur, ref.params)
    Q, N = np.asarray(ref.cloud_coarse.points), np.asarray(ref.cloud_coarse.normals)
    X = np.asarray(src.coarse.points)
    # The index behind a duck: the fit's Python loop on it (``fast.scale_loops``, its own
    # loop, is compared with that in test_scale_loops.py).
    fits = [
        fit_similarity(Q, N, index, X, T_init=np.eye(4))
        for index in (ref.kdtree, _Plain(ref.coarse_index))
    ]
    assert np.array_equal(fits[0].T_similarity, fits[1].T_similarity)
    assert fits[0].scale == fits[1].scale and fits[0].overlap_fraction == fits[1].overlap_fraction


def test_the_matched_fraction_is_the_kd_trees() -> None:
    from server.estimation.icp_scale import matched_fraction

    rng = np.random.default_rng(3)
    ref = ReferenceModel(synth.blob_cloud())
    cur = np.asarray(ref.cloud_coarse.points)[::2] + rng.normal(0.0, 0.03, (1, 3))
    for dist in (0.02, 0.05, 0.1):
        d, _ = cKDTree(cur).query(ref.core_mm, k=1, distance_upper_bound=dist)
        expected = float(np.mean(np.isfinite(d)))
        assert 0.0 < expected < 1.0
        assert matched_fraction(ref.core_mm, cur, match_distance_mm=dist) == expected


@pytest.mark.parametrize("shrink", [1.0, 0.97, 1.03])
def test_the_scale_fits_one_pass_equations_are_numpys(shrink: float) -> None:
    """``icp_scale_fast`` against ``icp_scale._equations`` (numpy), through the whole fit."""
    ref = ReferenceModel(synth.blob_cloud())
    a = np.radians(0.4)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    cur = synth.blob_cloud(T)
    c = cur.mean(axis=0)
    cur = c + shrink * (cur - c) + np.random.default_rng(5).normal(0.0, 0.0015, cur.shape)
    X = np.asarray(SourceClouds.of(cur, ref.params).coarse.points)
    Q, N = np.asarray(ref.cloud_coarse.points), np.asarray(ref.cloud_coarse.normals)
    # All eight parameters, whatever the view tells: the arithmetic is what is compared.
    p = ScaleFitParams(min_offset_sensitivity=0.0, min_scale_beside_offset_mm=0.0)
    plain, fast = (
        fit_similarity(Q, N, ref.coarse_index, X, T_init=np.eye(4), params=p, fast=f)
        for f in (False, True)
    )
    assert fast.iterations == plain.iterations and fast.overlap_fraction == plain.overlap_fraction
    assert fast.scale_observable == plain.scale_observable
    assert fast.scale == pytest.approx(plain.scale, abs=1e-12)
    np.testing.assert_allclose(fast.T_similarity, plain.T_similarity, rtol=0.0, atol=1e-12)
    assert fast.rmse_mm == pytest.approx(plain.rmse_mm, rel=1e-9)
    assert fast.scale_sensitivity_mm == pytest.approx(plain.scale_sensitivity_mm, rel=1e-9)
    assert plain.offset_observable and fast.offset_observable
    assert fast.offset_mm == pytest.approx(plain.offset_mm, abs=1e-12)
    if shrink != 1.0 and plain.scale_observable:
        assert plain.scale_change_pct == pytest.approx(100.0 * (shrink - 1.0), abs=0.5)
    assert abs(plain.offset_mm) < 0.003  # a shrink is not read as a lost layer


def test_a_remembered_query_is_a_fresh_ones() -> None:
    """``remember``: the same points asked again within the same or a smaller bound get a
    fresh query's answer (copies: the caller may change them), other points or a wider bound
    a query of their own."""
    rng = np.random.default_rng(5)
    ref = ReferenceModel(synth.blob_cloud())
    P = np.asarray(ref.cloud_coarse.points)
    Y = P + rng.normal(0.0, 0.04, P.shape)
    plain = CellIndex(P, 0.035, columns=True)
    kept = CellIndex(P, 0.035, columns=True, remember=2)
    d0, _ = kept.query(Y, distance_upper_bound=0.15)
    d0[:] = -1.0  # the caller's copy
    for bound in (0.15, 0.05, 0.02):
        want = plain.query(Y, distance_upper_bound=bound)
        got = kept.query(Y.copy(), distance_upper_bound=bound)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    wider = kept.query(Y, distance_upper_bound=0.3)  # beyond what it remembers: asked
    assert np.array_equal(wider[1], plain.query(Y, distance_upper_bound=0.3)[1])
    calls = []
    original = nearest._query
    try:
        nearest._query = lambda *a: calls.append(1) or original(*a)  # type: ignore[assignment]
        kept.query(Y, distance_upper_bound=0.1)  # remembered (0.3's)
        kept.query(Y + 1e-9, distance_upper_bound=0.1)  # other points
    finally:
        nearest._query = original
    assert calls == [1]


def test_the_motion_readings_query_is_the_widest_of_a_clouds() -> None:
    """The motion reading asks first, for what the extent and the match check ask next of the
    same cloud at the same pose: the reference's index answers them from it."""
    from server.estimation import extent, motion_fit
    from server.estimation.verify import VerifyParams

    assert max(extent.BEYOND_MM, VerifyParams().neighbour_mm) <= motion_fit._ASKED_MM
    assert motion_fit._ASKED_MM >= motion_fit._NEAR_MM


def test_the_similarity_fits_first_matching_is_the_anisotropic_fits() -> None:
    """``icp_size.with_scale`` fits the similarity after the anisotropic fit, from the same
    rigid pose: the reference's index still remembers that fit's first matching, through
    its other iterations' (issue 27), and the fit is the one a fresh index gives."""
    from server.estimation.icp_aniso import fit_anisotropic

    ref = ReferenceModel(synth.blob_cloud())
    a = np.radians(0.5)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    X = np.asarray(SourceClouds.of(synth.blob_cloud(T) * 0.98, ref.params).coarse.points)
    Q, N = np.asarray(ref.cloud_coarse.points), np.asarray(ref.cloud_coarse.normals)
    fresh = fit_similarity(Q, N, CellIndex(Q, 0.035, columns=True), X, T_init=np.eye(4))
    calls: list[int] = []
    original = nearest._query
    try:
        nearest._query = lambda *a: calls.append(1) or original(*a)  # type: ignore[assignment]
        aniso = fit_anisotropic(
            Q, N, ref.coarse_index, X, source_normals=None, axes=np.eye(3), T_init=np.eye(4),
            params=ref.params.scale,
        )  # fmt: skip
        asked = len(calls)
        fit = fit_similarity(Q, N, ref.coarse_index, X, T_init=np.eye(4), params=ref.params.scale)
    finally:
        nearest._query = original
    # Python asks the first iteration's alone, the rest are asked in numba (``scale_loops``).
    assert asked == 1 and aniso.iterations == ref.params.scale.max_iterations
    assert len(calls) == asked  # its first remembered
    assert np.array_equal(fit.T_similarity, fresh.T_similarity)
    assert fit.iterations == fresh.iterations and fit.rmse_mm == fresh.rmse_mm


@pytest.mark.parametrize("columns", [False, True])
def test_the_buckets_are_numpys(columns: bool) -> None:
    """``nearest._bucket`` (a counting sort in numba) against ``_bucket_plain`` (numpy's
    stable argsort by cell), its oracle: the same order, cell starts and points, on points
    on the cells' borders too (a grid of the cell's size) and in a cloud with empty cells."""
    rng = np.random.default_rng(11)
    grid = np.stack(np.meshgrid(*[np.arange(6) * 0.05] * 3, indexing="ij"), -1).reshape(-1, 3)
    for P in (
        rng.uniform(-1.0, 1.0, (1300, 3)) * [2.0, 1.0, 0.3],
        grid,
        np.vstack([grid, grid[::-1], rng.normal(0.0, 0.4, (50, 3))]),
    ):
        index = CellIndex(P, 0.05, columns=columns)
        lo, dims = index.origin, index.dims
        want = nearest._bucket_plain(index.data, lo, index.cell_mm, dims)
        got = nearest._bucket(index.data, lo, index.cell_mm, dims)
        for a, b in zip(got, want, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        assert np.array_equal(index.order, want[0]) and np.array_equal(index._by_cell, want[2])
