"""``fast.scale_loops``: the scale fits' iterations after their first in one numba call, on
the reference's ``CellIndex``, against the fits' own Python loops (their oracle: the same
index behind a plain duck, the same one-pass equations), to rounding (issue 27)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)
from scipy.spatial.transform import Rotation

from server.estimation.fast import nearest
from server.estimation.fast.nearest import CellIndex
from server.estimation.icp import ReferenceModel, SourceClouds
from server.estimation.icp_aniso import fit_anisotropic
from server.estimation.icp_scale import ScaleFitParams, fit_similarity
from server.geometry.transforms import apply_T, make_T


class _Plain:
    """A ``CellIndex`` that is none: the fits run their Python loops on its answers."""

    def __init__(self, index: CellIndex) -> None:
        self.index, self.data = index, index.data

    def query(self, *args: Any, **kwargs: Any) -> Any:
        return self.index.query(*args, **kwargs)


def _scene(pct: tuple[float, float, float]) -> tuple[ReferenceModel, Any, Any, Any]:
    """The blob reference and a current cloud scaled by ``pct`` along its axes, moved."""
    ref = ReferenceModel(synth.blob_cloud())
    E = ref.T_oct_sample[:3, :3]
    cur = synth.blob_cloud()
    c = cur.mean(axis=0)
    cur = c + (cur - c) @ (E @ np.diag(1.0 + np.asarray(pct) / 100.0) @ E.T).T
    T = make_T(Rotation.from_euler("xyz", [0.3, -0.2, 0.5], degrees=True).as_matrix(), [0.01, 0, 0])
    cur = apply_T(T, cur) + np.random.default_rng(2).normal(0.0, 0.0015, cur.shape)
    X = np.asarray(SourceClouds.of(cur, ref.params).coarse.points)
    return ref, np.asarray(ref.cloud_coarse.points), np.asarray(ref.cloud_coarse.normals), X


@pytest.mark.parametrize("pct", [(0.0, 0.0, 0.0), (-3.0, -3.0, -3.0), (-3.0, -1.0, -5.0)])
def test_the_similarity_loop_is_the_python_loops(pct: tuple[float, float, float]) -> None:
    _, Q, N, X = _scene(pct)
    p = ScaleFitParams(min_offset_sensitivity=0.0, min_scale_beside_offset_mm=0.0)
    index = CellIndex(Q, 0.035, columns=True)
    one, plain = (
        fit_similarity(Q, N, tree, X, T_init=np.eye(4), params=p) for tree in (index, _Plain(index))
    )
    assert one.iterations == plain.iterations > 2
    assert one.overlap_fraction == plain.overlap_fraction
    assert (one.scale_observable, one.offset_observable) == (True, True)
    np.testing.assert_allclose(one.T_similarity, plain.T_similarity, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(one.T_ref_cur, plain.T_ref_cur, rtol=0.0, atol=1e-12)
    assert one.rmse_mm == pytest.approx(plain.rmse_mm, rel=1e-9)
    assert one.offset_mm == pytest.approx(plain.offset_mm, abs=1e-12)
    assert one.offset_std_mm == pytest.approx(plain.offset_std_mm, rel=1e-9)


@pytest.mark.parametrize("pct", [(0.0, 0.0, 0.0), (-3.0, -3.0, -3.0), (-3.0, -1.0, -5.0)])
def test_the_anisotropic_loop_is_the_python_loops(pct: tuple[float, float, float]) -> None:
    ref, Q, N, X = _scene(pct)
    index = CellIndex(Q, 0.035, columns=True)
    one, plain = (
        fit_anisotropic(
            Q,
            N,
            tree,
            X,
            source_normals=None,
            axes=ref.T_oct_sample[:3, :3],
            T_init=np.eye(4),
            params=ref.params.scale,
        )
        for tree in (index, _Plain(index))
    )
    assert one.iterations == plain.iterations > 2
    assert one.overlap_fraction == plain.overlap_fraction and one.axis_told == plain.axis_told
    np.testing.assert_allclose(one.T_affine, plain.T_affine, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(one.T_ref_cur, plain.T_ref_cur, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(one.axis_scale, plain.axis_scale, rtol=0.0, atol=1e-12)
    assert one.rmse_mm == pytest.approx(plain.rmse_mm, rel=1e-9)
    assert one.offset_mm == pytest.approx(plain.offset_mm, abs=1e-12)


def test_only_the_first_iterations_query_is_pythons() -> None:
    """The loops ask the index from numba after the first iteration: Python's query kernel
    is called once a fit (its first matching; on main, once an iteration)."""
    _, Q, N, X = _scene((-3.0, -3.0, -3.0))
    calls: list[int] = []
    original = nearest._query
    try:
        nearest._query = lambda *a: calls.append(1) or original(*a)  # type: ignore[assignment]
        fit = fit_similarity(Q, N, CellIndex(Q, 0.035, columns=True), X, T_init=np.eye(4))
        aniso = fit_anisotropic(
            Q, N, CellIndex(Q, 0.035, columns=True), X, source_normals=None, axes=np.eye(3),
            T_init=np.eye(4),
        )  # fmt: skip
    finally:
        nearest._query = original
    assert fit.iterations > 2 and aniso.iterations > 2
    assert len(calls) == 2
