"""The registration weighted to a marked site (issue 23, point 2): on synthetic clouds of a
bumpy surface deformed by a smooth field, the site's TRE after the weighted refinement comes
down from the plain ICP's to near the floor of the site's own rigid fit; on an undeformed
cloud it stays where the plain fit is. And the pose covariance carried to the site's points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.estimation.icp import ReferenceModel, register
from server.estimation.icp_params import IcpParams
from server.estimation.site import SiteParams, SiteRegion, refine_at_site
from server.estimation.uncertainty import points_rms_std_mm
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T

SITE = SiteRegion(center_mm=(2.0, 2.5), radius_mm=0.4)


def _surface() -> FloatArray:
    """A 5 x 5 mm bumpy surface on a 20 µm grid (bumps of ~0.25 mm: lateral detail)."""
    rng = np.random.default_rng(1)
    omega = rng.normal(scale=1 / 0.25, size=(40, 2))
    phase = rng.uniform(0, 2 * np.pi, 40)
    amp = rng.normal(size=40) * 0.01
    g = np.arange(1.0, 6.0, 0.02)
    X, Y = np.meshgrid(g, g, indexing="ij")
    xy = np.c_[X.ravel(), Y.ravel()]
    dome = 0.2 * np.exp(-((xy[:, 0] - 3) ** 2 + (xy[:, 1] - 3.5) ** 2) / 3.0)
    return np.c_[xy, 1.0 + dome + np.cos(xy @ omega.T + phase) @ amp]


def _deformed(ref: FloatArray, rms_um: float) -> FloatArray:
    """Each material point displaced in depth by a smooth field (1.5 mm long), rms ``rms_um``:
    the tissue swelled and bent. (A lateral slip of material along a surface that keeps its
    shape is what no registration of surfaces can see; the simulator's deformations have it
    too, and their floor counts it.)"""
    rng = np.random.default_rng(2)
    omega = rng.normal(scale=1 / 1.5, size=(30, 2))
    phase = rng.uniform(0, 2 * np.pi, 30)
    d = np.zeros_like(ref)
    d[:, 2] = np.cos(ref[:, :2] @ omega.T + phase) @ rng.normal(size=30)
    d -= d.mean(axis=0)
    if rms_um == 0.0:
        return ref.copy()
    return ref + d * (rms_um / 1000.0 / np.sqrt((d**2).sum(axis=1).mean()))


def _site_tre_um(T_ref_cur: FloatArray, ref: FloatArray, cur: FloatArray) -> float:
    """rms over the site's material of (the estimate's image of it now − it at the reference)."""
    inside = SITE.inside(ref)
    e = apply_T(T_ref_cur, cur[inside]) - ref[inside]
    return 1000.0 * float(np.sqrt(np.mean((e**2).sum(axis=1))))


def _depth_um(T_ref_cur: FloatArray, ref: FloatArray, cur: FloatArray) -> float:
    """The depth (z) part of ``_site_tre_um``."""
    inside = SITE.inside(ref)
    e = apply_T(T_ref_cur, cur[inside]) - ref[inside]
    return 1000.0 * float(np.sqrt(np.mean(e[:, 2] ** 2)))


def _floor_um(ref: FloatArray, cur: FloatArray) -> float:
    """The best rigid fit of the site's own material (Kabsch)."""
    inside = SITE.inside(ref)
    P, Q = cur[inside], ref[inside]
    U, _, Vt = np.linalg.svd((P - P.mean(0)).T @ (Q - Q.mean(0)))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    r = apply_T(make_T(R, Q.mean(0) - R @ P.mean(0)), P) - Q
    return 1000.0 * float(np.sqrt(np.mean((r**2).sum(axis=1))))


@pytest.fixture(scope="module")
def model() -> tuple[FloatArray, ReferenceModel]:
    ref = _surface()
    return ref, ReferenceModel(ref, params=IcpParams(fast=False))


def _moved(ref: FloatArray, rms_um: float) -> tuple[FloatArray, FloatArray]:
    T_move = make_T(Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix(), [0.05, -0.03, 0.02])
    return apply_T(T_move, _deformed(ref, rms_um)), T_move


def test_the_weighting_brings_a_deformed_site_back_near_its_floor(
    model: tuple[FloatArray, ReferenceModel],
) -> None:
    ref, reference = model
    cur, T_move = _moved(ref, 20.0)
    start = invert_T(T_move) @ make_T(np.eye(3), [0.01, 0.0, 0.0])
    plain = register(reference, cur, T_init=start)
    fit = refine_at_site(reference, cur, T_ref_cur=plain.T_ref_cur, site=SITE)
    floor = _floor_um(ref, cur)
    before, after = _site_tre_um(plain.T_ref_cur, ref, cur), _site_tre_um(fit.T_ref_cur, ref, cur)
    # Measured: plain ICP 20.8 µm (14.3 of it in depth), weighted 5.9 (1.5), floor 1.2; what
    # is left is lateral, along a site whose bumps pin it down weakly.
    assert before > 15.0 and floor < 2.0
    assert after < 0.4 * before
    assert after <= floor + 5.0
    assert _depth_um(fit.T_ref_cur, ref, cur) < 3.0 < 10.0 < _depth_um(plain.T_ref_cur, ref, cur)
    assert fit.n_site_matches > 1000  # every point of the disc
    assert fit.tre_std_um is not None and 0.0 < fit.tre_std_um < 20.0
    # With every point weighing the same, it is a plain fit: no better at the site.
    unweighted = refine_at_site(
        reference, cur, T_ref_cur=plain.T_ref_cur, site=SITE, params=SiteParams(floor_share=1000.0)
    )
    assert _site_tre_um(unweighted.T_ref_cur, ref, cur) > 2.0 * after


def test_an_undeformed_sample_stays_registered(model: tuple[FloatArray, ReferenceModel]) -> None:
    ref, reference = model
    cur, T_move = _moved(ref, 0.0)
    fit = refine_at_site(
        reference, cur, T_ref_cur=invert_T(T_move) @ make_T(np.eye(3), [0.003, -0.002, 0.001]),
        site=SITE,
    )  # fmt: skip
    assert _site_tre_um(fit.T_ref_cur, ref, cur) < 0.5


def test_the_covariance_is_carried_to_the_points() -> None:
    cov = np.zeros((6, 6))
    cov[0, 0] = (0.002) ** 2  # 2 µm along x
    cov[5, 5] = (0.001) ** 2  # 1 mrad about z
    # A point 1 mm along x from the origin: 2 µm along x, 1 µm along y (+ 0.3 µm floors).
    got = points_rms_std_mm(cov, np.array([[1.0, 0.0, 0.0]]), origin=[0.0, 0.0, 0.0])
    assert got == pytest.approx(np.sqrt(0.002**2 + 0.001**2 + 3 * 0.0003**2), rel=1e-9)
    # At the origin the turn moves nothing.
    at_origin = points_rms_std_mm(cov, np.zeros((1, 3)), origin=[0.0, 0.0, 0.0])
    assert at_origin == pytest.approx(np.sqrt(0.002**2 + 3 * 0.0003**2), rel=1e-9)
