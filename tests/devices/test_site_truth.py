"""The true TRE at a marked site (issue 23, point 3), against cases checked by hand: a
translation of the site's material is its TRE and leaves no floor; a uniform shrink of a
disc about its centre leaves a floor of (1 − s)·r/√2; a simulated sample moved by a known
translation shows it at its site, and a cut one keeps its site's material where it was."""

from __future__ import annotations

import numpy as np
import pytest

from server.devices.sim.changes import apply_changes
from server.devices.sim.samples import procedural_sample
from server.devices.sim.site_truth import site_material, site_tre, site_tre_now
from server.geometry.transforms import pose_to_T


def test_a_translation_is_the_tre_and_leaves_no_floor() -> None:
    rng = np.random.default_rng(0)
    A = rng.uniform(0, 1, size=(50, 3))
    tre = site_tre(A, A + np.array([0.003, 0.004, 0.0]))  # 3, 4, 0 µm: 5 µm each
    assert (tre.rms_um, tre.p95_um, tre.lateral_um) == pytest.approx((5.0, 5.0, 5.0))
    assert tre.depth_um == pytest.approx(0.0, abs=1e-9)
    assert tre.floor_um == pytest.approx(0.0, abs=1e-6)
    tre = site_tre(A, A + np.array([0.0, 0.0, -0.002]))
    assert (tre.rms_um, tre.lateral_um, tre.depth_um) == pytest.approx((2.0, 0.0, 2.0))


def test_a_shrunk_disc_leaves_its_floor() -> None:
    # A uniform disc of radius 0.5 mm shrunk by 3 % about its centre: every point moves by
    # 0.03 ρ towards it; no rigid motion takes that out: floor = 0.03 · rms ρ = 0.03 · r/√2.
    g = np.arange(-0.5, 0.5001, 0.002)
    X, Y = np.meshgrid(g, g)
    keep = np.hypot(X, Y) <= 0.5
    A = np.c_[X[keep] + 4.0, Y[keep] + 4.5, np.full(keep.sum(), 1.0)]
    c = np.array([4.0, 4.5, 1.0])
    tre = site_tre(A, c + 0.97 * (A - c))
    assert tre.floor_um == pytest.approx(1000 * 0.03 * 0.5 / np.sqrt(2), rel=0.01)  # 10.6 µm
    assert tre.rms_um == pytest.approx(tre.floor_um, rel=1e-6)  # centred: nothing rigid
    assert tre.depth_um == pytest.approx(0.0, abs=1e-9)


def test_a_simulated_site_moved_cut_and_deformed() -> None:
    fly = procedural_sample("fly")
    T_ref = pose_to_T([5.0, 4.0, 0.6, 0.0, 0.0, 10.0])
    site = site_material(fly, T_ref, center_mm=(5.0, 4.0), radius_mm=0.3)
    assert len(site.points_ref_mm) > 1000  # a 10 µm grid over most of a 0.3 mm disc
    assert np.all(np.hypot(*(site.points_ref_mm[:, :2] - [5.0, 4.0]).T) <= 0.3)
    T_now = T_ref.copy()
    T_now[:3, 3] += [0.006, 0.0, -0.008]  # put back 10 µm off
    moved = site_tre_now(site, fly, T_now)
    assert moved.rms_um == pytest.approx(10.0, abs=1e-6)
    assert (moved.lateral_um, moved.depth_um) == pytest.approx((6.0, 8.0), abs=1e-6)
    assert moved.floor_um == pytest.approx(0.0, abs=1e-6)
    # Cut off the far end: the site's material stays where it was.
    cut = apply_changes(fly, [{"cut": {"fraction": 0.2, "side": "-x"}}])
    assert (
        site_tre_now(site, cut, T_ref @ cut.T_mesh_sample @ np.linalg.inv(fly.T_mesh_sample)).rms_um
        < 1e-6
    )
    # Deformed: the material moved non-rigidly, so a floor above 0 and a TRE at least it.
    bent = apply_changes(fly, [{"deform": {"amplitude_um": 10.0, "seed": 2}}])
    tre = site_tre_now(site, bent, T_ref @ bent.T_mesh_sample @ np.linalg.inv(fly.T_mesh_sample))
    assert 0.2 < tre.floor_um <= tre.rms_um < 30.0
