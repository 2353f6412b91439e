"""The size per axis (issue 24, point 3): an anisotropic scale recovered on a synthetic cloud,
a thickness the view cannot tell held and said, and a cut, shrunk sample's size measured."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from server.estimation.icp import ReferenceModel
from server.estimation.icp_aniso import fit_anisotropic
from server.estimation.icp_pose import refine_pose
from server.geometry.pca import pca_frame
from server.geometry.transforms import apply_T, invert_T, make_T

FloatArray = npt.NDArray[np.float64]


def _mesa(a_mm: float, b_mm: float, *, dome_mm: float, wall_mm: float) -> FloatArray:
    """A sample seen from above: a domed elliptic top (half axes a, b) with a bump, on steep
    walls ``wall_mm`` deep, sampled every 20 µm as a scan resolves them: (n, 3), z down."""
    pitch = 0.02
    x, y = np.meshgrid(np.arange(-a_mm, a_mm, pitch), np.arange(-b_mm, b_mm, pitch))
    x, y = x.ravel(), y.ravel()
    rho = (x / a_mm) ** 2 + (y / b_mm) ** 2
    x, y, rho = x[rho < 1.0], y[rho < 1.0], rho[rho < 1.0]
    bump = 0.03 * np.exp(-((x - 0.4 * a_mm) ** 2 + (y - 0.3 * b_mm) ** 2) / 0.08)
    top = np.column_stack([x, y, -wall_mm - dome_mm * (1.0 - rho) - bump])
    angle, depth = np.meshgrid(
        np.arange(0.0, 2.0 * np.pi, pitch / a_mm), np.arange(-wall_mm, 0.0, pitch)
    )
    walls = np.column_stack(
        [a_mm * np.cos(angle.ravel()), b_mm * np.sin(angle.ravel()), depth.ravel()]
    )
    return np.vstack([top, walls]) + np.array([4.0, 4.5, 1.0])


def _normals(points: FloatArray, k: int = 12) -> FloatArray:
    _, idx = cKDTree(points).query(points, k=k)
    out = np.empty_like(points)
    for i, nb in enumerate(idx):
        q = points[nb] - points[nb].mean(axis=0)
        n = np.linalg.eigh(q.T @ q)[1][:, 0]
        out[i] = n if n[2] < 0 else -n
    return out


def _scaled(points: FloatArray, E: FloatArray, pct: tuple[float, float, float]) -> FloatArray:
    """``points`` scaled by ``pct`` (%) along the columns of ``E`` about their centroid."""
    c = points.mean(axis=0)
    A = E @ np.diag(1.0 + np.asarray(pct) / 100.0) @ E.T
    return c + (points - c) @ A.T


def test_an_anisotropic_scale_is_recovered_per_axis() -> None:
    ref = _mesa(1.6, 1.0, dome_mm=0.3, wall_mm=0.3)
    E = pca_frame(ref).T_oct_sample[:3, :3]
    cur = _scaled(ref, E, (-3.0, -1.0, -5.0))  # shorter, narrower, flatter
    T_move = make_T(
        Rotation.from_euler("xyz", [1.0, -0.5, 3.0], degrees=True).as_matrix(), [0.05, -0.03, 0.02]
    )
    cur = apply_T(T_move, cur)
    T_init = invert_T(T_move)  # the rigid motion back, as ICP would start
    fit = fit_anisotropic(
        ref, _normals(ref), cKDTree(ref), cur, source_normals=_normals(cur), axes=E, T_init=T_init
    )
    assert all(fit.axis_told), fit.axis_sensitivity_mm
    np.testing.assert_allclose(fit.axis_change_pct, [-3.0, -1.0, -5.0], atol=0.05)
    # The rigid part is the motion undone: the material's, free of the scale.
    R_err = fit.T_ref_cur[:3, :3] @ T_move[:3, :3]
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(R_err).as_rotvec())) < 0.02
    words = fit.held_words()  # nothing held: at most the offset, where it is not told
    assert words is None or words.startswith("the view tells the size along every axis")


def test_a_thickness_the_view_cannot_tell_is_held_and_said() -> None:
    ref = _mesa(1.6, 1.0, dome_mm=0.05, wall_mm=0.2)  # nearly flat: thicker looks deeper
    E = pca_frame(ref).T_oct_sample[:3, :3]
    cur = _scaled(ref, E, (-3.0, -3.0, -3.0))  # shrunk: the thickness too, unseen
    fit = fit_anisotropic(
        ref, _normals(ref), cKDTree(ref), cur, source_normals=_normals(cur), axes=E,
        T_init=np.eye(4),
    )  # fmt: skip
    assert fit.axis_told == (True, True, False)
    np.testing.assert_allclose(fit.axis_change_pct, [-3.0, -3.0, -3.0], atol=0.05)
    words = fit.held_words()
    assert words is not None and "thickness (e3)" in words
    if not fit.offset_observable:
        assert "nor a surface layer lost" in words


def test_a_cut_shrunk_sample_has_its_size_measured() -> None:
    """A fifth cut off one end, the rest shrunk by 3 %: before issue 24 the size of a sample
    with less than 90 % of its reference found again was not measured at all."""
    ref = _mesa(1.6, 1.0, dome_mm=0.3, wall_mm=0.3)
    reference = ReferenceModel(ref)
    E = reference.T_oct_sample[:3, :3]
    s1 = (ref - ref.mean(axis=0)) @ E[:, 0]
    kept = ref[s1 < np.quantile(s1, 0.78)]  # cut off the +e1 end
    cur = _scaled(kept, E, (-3.0, -3.0, -3.0))
    T_move = make_T(
        Rotation.from_euler("xyz", [0.5, 0.3, -2.0], degrees=True).as_matrix(), [0.02, 0.01, 0.0]
    )
    cur = apply_T(T_move, cur)
    T_true = T_move @ reference.T_oct_sample
    T, res = refine_pose(reference, cur, T_pca=T_true, T_previous=T_true)
    assert res.matched_reference_fraction is not None and res.matched_reference_fraction < 0.9
    assert res.scale_change_pct is not None, "a cut sample's size was not measured"
    assert abs(res.scale_change_pct + 3.0) < 0.3, res.scale_change_pct
    # Shrunk about the cut sample's own centroid: its pose is where the truth put it.
    c_ref, c_cur = kept.mean(axis=0), cur.mean(axis=0)
    T_est_material = T @ invert_T(reference.T_oct_sample)
    assert np.linalg.norm(apply_T(T_est_material, c_ref[None])[0] - c_cur) < 0.005


def test_a_verdict_says_the_size_per_axis_and_what_the_view_cannot_tell() -> None:
    from server.estimation.quality import PoseQuality, change_words

    q = PoseQuality(
        n_points=1000,
        eigenvalues_mm2=np.ones(3),
        eigen_ratios=np.ones(2),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.005,
        scale_change_pct=-4.4,
        scale_change_axes_pct=(-2.9, -2.9, -7.4),
        scale_held="the view cannot tell the width (e2) change: taken as the change of the "
        "axes it tells",
        changed=True,
    )
    words = change_words(q) or ""
    assert "-2.9 % along its length" in words and "-7.4 % in thickness" in words
    assert "cannot tell the width (e2) change" in words


@pytest.mark.parametrize("pct", [(-3.0, -1.0, -5.0), (0.0, 0.0, 0.0)])
def test_the_anisotropic_fits_one_pass_equations_are_numpys(
    pct: tuple[float, float, float],
) -> None:
    """``aniso_fast`` against ``icp_aniso._equations`` (numpy), through the whole fit: the
    same fit to rounding (their sums add in other orders), a flattened mesa and an unchanged
    one, moved."""
    ref = _mesa(1.6, 1.0, dome_mm=0.3, wall_mm=0.3)
    E = pca_frame(ref).T_oct_sample[:3, :3]
    rng = np.random.default_rng(1)
    cur = _scaled(ref, E, pct) + rng.normal(scale=0.002, size=ref.shape)
    T_move = make_T(
        Rotation.from_euler("xyz", [1.0, -0.5, 3.0], degrees=True).as_matrix(), [0.05, -0.03, 0.02]
    )
    cur = apply_T(T_move, cur)
    fits = [
        fit_anisotropic(
            ref,
            _normals(ref),
            cKDTree(ref),
            cur,
            source_normals=None,
            axes=E,
            T_init=invert_T(T_move),
            fast=fast,
        )
        for fast in (False, True)
    ]
    plain, fast = fits
    assert plain.axis_told == fast.axis_told and plain.iterations == fast.iterations
    assert plain.offset_observable == fast.offset_observable
    np.testing.assert_allclose(fast.T_affine, plain.T_affine, atol=1e-9)
    np.testing.assert_allclose(fast.T_ref_cur, plain.T_ref_cur, atol=1e-9)
    np.testing.assert_allclose(fast.axis_sensitivity_mm, plain.axis_sensitivity_mm, rtol=1e-9)
    assert fast.overlap_fraction == plain.overlap_fraction
    assert abs(fast.rmse_mm - plain.rmse_mm) < 1e-12
