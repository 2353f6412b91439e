"""Changed samples: each change does what it says, keeps material coordinates, and the truth
is the rigid motion of the material (issue 9, point 2)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from server.devices.sim.change_specs import parse_changes
from server.devices.sim.changes import apply_changes
from server.devices.sim.mesh_ops import MeshState, rigid_fit
from server.devices.sim.rig import SimulatedRig
from server.devices.sim.samples import (
    SampleModel,
    procedural_sample,
    visible_margin_mm,
    visible_surface_points,
)
from server.geometry.transforms import apply_T, invert_T, make_T, pose_to_T


def _volume_mm3(mesh: o3d.geometry.TriangleMesh) -> float:
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6)


def _area_weights(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    w = np.zeros(len(V))
    np.add.at(w, F.ravel(), np.repeat(area / 3, 3))
    return w


def _in_sample_frame(model: SampleModel, points: np.ndarray) -> np.ndarray:
    return apply_T(invert_T(model.T_mesh_sample), points)


@pytest.mark.parametrize(
    ("name", "side"), [("fly", "+x"), ("fly", "-x"), ("branch", "+y"), ("branch", "-z")]
)
def test_cut_removes_the_fraction_and_closes_the_mesh(name: str, side: str) -> None:
    ref = procedural_sample(name)
    cut = apply_changes(ref, [{"cut": {"fraction": 0.2, "side": side}}])
    assert _volume_mm3(cut.mesh) / _volume_mm3(ref.mesh) == pytest.approx(0.8, abs=0.01)
    # Closed again: every edge is shared by exactly two triangles, in opposite directions.
    F = np.asarray(cut.mesh.triangles)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    assert len({tuple(e) for e in directed}) == len(directed)
    assert {tuple(e) for e in directed} == {(b, a) for a, b in directed}
    # What is left is on the kept side of one plane, and the OCT no longer sees the rest.
    axis, sign = "xyz".index(side[1]), 1.0 if side[0] == "+" else -1.0
    h_ref = sign * _in_sample_frame(ref, np.asarray(ref.mesh.vertices))[:, axis]
    h_cut = sign * _in_sample_frame(cut, np.asarray(cut.mesh.vertices))[:, axis]
    assert h_cut.max() < h_ref.max() - 0.05
    P = visible_surface_points(cut.mesh)
    h_seen = sign * _in_sample_frame(cut, P)[:, axis]
    assert h_seen.max() <= h_cut.max() + 1e-5  # the ray caster works in float32
    if side == "-z":  # a cut off the top: the OCT sees the closed cut face, not the inside
        assert np.mean(np.abs(h_seen - h_cut.max()) < 1e-5) > 0.3
    assert cut.change is not None
    if side[1] != "z":  # cut off a side, the OCT sees less of it (from the top: the cut face)
        assert cut.change.visible_change_pct < -5.0


def test_cut_keeps_material_coordinates_and_the_reference_truth() -> None:
    ref = procedural_sample("fly")
    cut = apply_changes(ref, {"cut": {"fraction": 0.2, "side": "-x"}})
    assert cut.change is not None
    np.testing.assert_array_equal(cut.T_mesh_sample, ref.T_mesh_sample)
    np.testing.assert_array_equal(cut.change.material_mm, np.asarray(cut.mesh.vertices))
    # The kept vertices are the reference's own; the new ones lie on its surface or the cap.
    distance, _ = cKDTree(np.asarray(ref.mesh.vertices)).query(np.asarray(cut.mesh.vertices))
    assert np.mean(distance < 1e-12) > 0.7
    assert cut.change.scale_change_pct is None and cut.change.fit_rms_um == 0.0


def test_shrink_3_pct_shrinks_the_rms_radius_by_3_pct_and_keeps_the_truth() -> None:
    ref = procedural_sample("branch")
    small = apply_changes(ref, [{"shrink": {"pct": 3.0}}])
    V0, V1 = np.asarray(ref.mesh.vertices), np.asarray(small.mesh.vertices)
    assert V1.shape == V0.shape  # vertex i is vertex i of the reference, moved
    w = _area_weights(V0, np.asarray(ref.mesh.triangles))
    c0, c1 = (w @ V0) / w.sum(), (w @ V1) / w.sum()
    rms = [np.sqrt(w @ ((V - c) ** 2).sum(axis=1) / w.sum()) for V, c in ((V0, c0), (V1, c1))]
    assert rms[1] / rms[0] == pytest.approx(0.97, abs=0.001)
    np.testing.assert_allclose(c1, c0, atol=1e-12)  # about the material's centroid
    # Its truth is where its material is: centroid and orientation, i.e. the reference frame.
    np.testing.assert_allclose(small.T_mesh_sample, ref.T_mesh_sample, atol=1e-12)
    assert small.change is not None and small.change.scale_change_pct == pytest.approx(-3.0)
    np.testing.assert_allclose(small.change.material_mm, V0)


def test_the_truth_of_a_moved_and_shrunk_sample_is_its_material_centroid() -> None:
    """The rigid fit on its own: material moved by a known rigid motion after a 3 % shrink
    about its centroid gives back exactly that motion, centred on the material."""
    ref = procedural_sample("fly")
    M = np.asarray(ref.mesh.vertices)
    F = np.asarray(ref.mesh.triangles, dtype=np.int64)
    w = _area_weights(M, F)
    c = (w @ M) / w.sum()
    T = make_T(Rotation.from_euler("xyz", [3.0, -2.0, 25.0], degrees=True).as_matrix(), [1, 2, 0])
    fit, rms_mm = rigid_fit(MeshState(V=apply_T(T, c + 0.97 * (M - c)), M=M, F=F))
    np.testing.assert_allclose(fit, T, atol=1e-9)
    assert 0.0 < rms_mm < 0.05


def test_anisotropic_scale_changes_each_axis_as_asked() -> None:
    ref = procedural_sample("fly")
    scaled = apply_changes(ref, [{"scale": {"pct": [-2.0, 0.0, 1.0]}}])
    assert scaled.change is not None
    np.testing.assert_allclose(scaled.change.scale_change_axes_pct, [-2.0, 0.0, 1.0], atol=0.1)
    # The long axis shortened by 2 %, measured on the mesh in the sample frame.
    x0 = np.ptp(_in_sample_frame(ref, np.asarray(ref.mesh.vertices))[:, 0])
    x1 = np.ptp(_in_sample_frame(scaled, np.asarray(scaled.mesh.vertices))[:, 0])
    assert x1 / x0 == pytest.approx(0.98, abs=0.002)


def test_deform_has_its_amplitude_is_smooth_and_seeded() -> None:
    ref = procedural_sample("branch")
    spec = {"deform": {"amplitude_um": 10.0, "correlation_mm": 1.0, "seed": 3}}
    a, b = apply_changes(ref, [spec]), apply_changes(ref, [spec])
    other = apply_changes(ref, [{"deform": {**spec["deform"], "seed": 4}}])
    V0 = np.asarray(ref.mesh.vertices)
    d = np.asarray(a.mesh.vertices) - V0
    rms_um = 1000 * np.sqrt(np.mean((d**2).sum(axis=1)))
    assert rms_um == pytest.approx(10.0, rel=0.2)
    np.testing.assert_array_equal(np.asarray(b.mesh.vertices), np.asarray(a.mesh.vertices))
    assert np.abs(np.asarray(other.mesh.vertices) - np.asarray(a.mesh.vertices)).max() > 1e-3
    # Smooth: vertices within 50 µm of each other move alike (≪ the amplitude apart).
    pairs = cKDTree(V0).query_pairs(0.05, output_type="ndarray")
    jump_um = 1000 * np.linalg.norm(d[pairs[:, 0]] - d[pairs[:, 1]], axis=1)
    assert np.percentile(jump_um, 95) < 2.0
    # A deformation, not a move: the rigid fit is (to second order) the reference frame.
    assert a.change is not None and a.change.fit_rms_um == pytest.approx(10.0, rel=0.05)
    err = invert_T(ref.T_mesh_sample) @ a.T_mesh_sample
    assert np.abs(err[:3, 3]).max() < 5e-4
    assert np.rad2deg(Rotation.from_matrix(err[:3, :3]).magnitude()) < 0.01


def test_the_material_in_view_of_a_deformed_sample_moved_off_the_truth() -> None:
    """A deformation moves the top (what the OCT sees) by its own rigid part, which the fit of
    all the material does not share: the floor of any top-view estimate. A removal leaves
    the material where it was, so the floor is 0; a shrink about the material's centroid
    slides the top (not along a turn)."""
    fly = procedural_sample("fly")
    seen = {
        kind: apply_changes(fly, [spec]).change.visible_fit_error  # type: ignore[union-attr]
        for kind, spec in {
            "deform": {"deform": {"amplitude_um": 10.0, "correlation_mm": 1.0, "seed": 2}},
            "cut": {"cut": {"fraction": 0.2, "side": "+x"}},
            "shrink": {"shrink": {"pct": 3.0}},
        }.items()
    }
    assert seen["deform"][1] > 0.15  # 0.26° for this seed
    assert seen["cut"] == (0.0, 0.0)
    assert seen["shrink"][1] < 0.005 and 3.0 < seen["shrink"][0] < 15.0  # 3 % of ~0.26 mm


def test_erode_removes_a_layer_of_the_given_depth() -> None:
    ref = procedural_sample("branch")
    eroded = apply_changes(ref, [{"erode": {"depth_um": 10.0}}])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(ref.mesh))
    query = o3d.core.Tensor(np.asarray(eroded.mesh.vertices, dtype=np.float32))
    depth_um = 1000 * scene.compute_distance(query).numpy()
    assert np.median(depth_um) == pytest.approx(10.0, rel=0.2)
    assert _volume_mm3(eroded.mesh) < _volume_mm3(ref.mesh)
    np.testing.assert_array_equal(eroded.T_mesh_sample, ref.T_mesh_sample)  # a removal
    # Parts thinner than twice the depth go whole: the fly's 24 µm wings at 15 µm.
    fly = procedural_sample("fly")
    worn = apply_changes(fly, [{"erode": {"depth_um": 15.0}}])
    assert len(worn.mesh.vertices) < len(fly.mesh.vertices) - 500


def test_changes_combine_in_order() -> None:
    ref = procedural_sample("fly")
    both = apply_changes(ref, [{"cut": {"fraction": 0.2, "side": "+x"}}, {"shrink": {"pct": 3.0}}])
    assert both.change is not None and [c.kind for c in both.change.changes] == ["cut", "shrink"]
    assert both.change.scale_change_pct == pytest.approx(-3.0)
    assert both.change.volume_change_pct == pytest.approx(100 * (0.8 * 0.97**3 - 1), abs=0.5)
    np.testing.assert_allclose(both.T_mesh_sample, ref.T_mesh_sample, atol=1e-12)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"cut": {"fraction": 1.5, "side": "+x"}}, "fraction"),
        ({"cut": {"fraction": 0.2, "side": "up"}}, "side"),
        ({"shrink": {"pct": 3}, "erode": {"depth_um": 5}}, "exactly one of"),
        ({"melt": {"pct": 3}}, "melt"),
        ({"scale": {"pct": [1, 2]}}, "pct"),
        ({"deform": {"amplitude_um": -1}}, "amplitude_um"),
    ],
)
def test_bad_change_specs_are_refused_clearly(spec: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        parse_changes([spec])


def test_the_rig_places_a_changed_sample_by_its_true_frame() -> None:
    rig = SimulatedRig(preset="quarter", sample="fly", seed=2)
    pose = [4.0, 4.5, 1.0, 2.0, -1.0, 15.0]
    T = rig.place_sample_at_pose(pose, change=[{"shrink": {"pct": 3.0}}])
    np.testing.assert_allclose(T, pose_to_T(pose), atol=1e-9)
    np.testing.assert_allclose(rig.true_T_oct_sample(), pose_to_T(pose), atol=1e-9)
    assert rig.true_scale_change_pct() == pytest.approx(-3.0)
    assert rig.sample.change is not None and rig.sample.change.reference.name == "fly"
    # A new change applies to the reference, not on top of the last one.
    rig.place_sample_at_pose(pose, change=[{"cut": {"fraction": 0.2, "side": "+x"}}])
    assert rig.true_scale_change_pct() is None
    assert rig.sample.change is not None and rig.sample.change.reference.name == "fly"
    rig.place_sample_at_pose(pose, sample="fly")
    assert rig.sample.change is None and rig.true_scale_change_pct() is None
    T = rig.place_sample_randomly(seed=3, change=[{"scale": {"pct": [2.0, 0.0, 0.0]}}])
    assert visible_margin_mm(rig.sample, T_oct_sample=T) > 0.0
    np.testing.assert_allclose(rig.true_T_oct_sample(), T, atol=1e-9)


def test_a_change_that_leaves_nothing_to_see_is_refused() -> None:
    ref = procedural_sample("ant")
    with pytest.raises(ValueError, match="visible"):
        apply_changes(ref, [{"cut": {"fraction": 0.85, "side": "+x"}}] * 3)


def test_the_placement_route_puts_back_a_changed_sample(tmp_path) -> None:
    """`POST /api/v1/sim/placement` with a change: the true pose set is the material's, the
    true shrinkage is in the answer, an impossible change is a 422 that leaves the sample as
    it was."""
    from kits.api_testkit import assert_problem, make_settings, running_app

    with running_app(make_settings(tmp_path)) as api:
        body = {"sample": "fly", "translation_mm": [4.0, 4.5, 1.0], "rotation_deg": [0, 0, 10]}
        r = api.post(
            "/api/v1/sim/placement",
            role="operator",
            json=body | {"change": [{"shrink": {"pct": 3}}]},
        )
        assert r.status_code == 200, r.text
        placed = r.json()
        assert placed["true_scale_change_pct"] == pytest.approx(-3.0, abs=0.1)
        np.testing.assert_allclose(placed["translation_mm"], body["translation_mm"], atol=1e-9)
        sim = api.ctx.rig.sim
        assert sim.sample.change is not None
        np.testing.assert_allclose(sim.true_T_oct_sample()[:3, 3], [4.0, 4.5, 1.0], atol=1e-9)
        sides = ("+x", "-x", "+y", "-y", "+z", "-z")
        too_much = body | {"change": [{"cut": {"fraction": 0.85, "side": s}} for s in sides]}
        r = api.post("/api/v1/sim/placement", role="operator", json=too_much)
        assert "cannot be applied" in assert_problem(r, 422)["detail"]
        assert sim.sample.change is not None  # still the 3 % shrunk fly
        assert sim.true_scale_change_pct() == pytest.approx(-3.0, abs=0.1)
        bad = body | {"change": [{"shrink": {"pct": 3}, "cut": {"fraction": 0.2, "side": "+x"}}]}
        assert_problem(api.post("/api/v1/sim/placement", role="operator", json=bad), 422)


def test_the_placement_route_puts_the_sample_back_on_another_day(tmp_path) -> None:
    """A placement starts a new scanner session by default (its levels in the answer), as a
    follow-up weeks after its reference does; ``new_session: false`` keeps it; a refused
    placement changes nothing."""
    from kits.api_testkit import assert_problem, make_settings, running_app

    with running_app(make_settings(tmp_path, realism="rig")) as api:
        scanner = api.ctx.rig.sim.scanner
        first = scanner.session
        body = {"sample": "fly", "translation_mm": [4.0, 4.5, 1.0], "rotation_deg": [0, 0, 10]}
        r = api.post("/api/v1/sim/placement", role="operator", json=body)
        assert r.status_code == 200, r.text
        second = scanner.session
        assert second != first
        assert r.json()["session_noise_floor_db"] == second.noise_floor_db
        assert r.json()["session_brightness_db"] == second.brightness_db
        kept = api.post(
            "/api/v1/sim/placement", role="operator", json=body | {"new_session": False}
        )
        assert kept.status_code == 200, kept.text
        assert scanner.session == second
        away = body | {"translation_mm": [40.0, 4.5, 1.0]}
        assert_problem(api.post("/api/v1/sim/placement", role="operator", json=away), 422)
        assert scanner.session == second
        again = api.post("/api/v1/sim/placement", role="operator", json=body)
        assert scanner.session not in (first, second), again.text
