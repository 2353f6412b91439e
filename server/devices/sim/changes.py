"""Tissue that changes between sessions: a change spec applied to the sample put back.

A change list (``[{"cut": {"fraction": 0.2, "side": "+x"}}, {"shrink": {"pct": 3}}]``) is
applied in order to a reference :class:`SampleModel`. Every change keeps **material
coordinates**: vertex i of the changed mesh carries ``material_mm[i]``, where that material
point sat in the reference mesh (a cut adds the points on its cut edges and cap, also in
reference coordinates). Two kinds of change:

- *removal* (``cut``, ``erode``): material goes, what is left does not move; the surface an
  erosion uncovers is material that was beneath, so its material coordinates are where it is.
- *motion* (``shrink``, ``scale``, ``deform``): the material moves; its coordinates stay.

The **true pose** of the changed sample is the rigid motion of its material points: the
weighted best rigid fit (Kabsch) of the changed positions onto the material coordinates,
``T_fit``, applied to the reference's sample frame. A cut or eroded sample keeps the
reference's frame exactly; a shrunk one keeps its material centroid and orientation.
Material points are the mesh vertices weighted by their share of the surface area (lumped
vertex areas), and "the material's centroid" is their weighted mean: the same weights the
fit uses, so a shrink about it leaves the truth where it was.

Lengths in mm unless a name says ``_um``; axes and sides are in the sample's frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import open3d as o3d

from server.devices.sim.change_specs import (
    MOTION_KINDS,
    Cut,
    Deform,
    Erode,
    Scale,
    Shrink,
    changes_json,
    parse_changes,
)
from server.devices.sim.mesh_ops import (
    IntArray,
    MeshState,
    centroid,
    clip_state,
    components,
    keep_faces,
    kept_volume,
    rigid_fit,
    scale_change,
    vertex_normals,
    volume,
    weights,
)
from server.devices.sim.samples import (
    MIN_VISIBLE_POINTS,
    SampleChange,
    SampleModel,
    surface_hits,
    visible_surface_points,
)
from server.geometry.transforms import FloatArray, invert_T, pose_error


def apply_changes(reference: SampleModel, changes: Any) -> SampleModel:
    """The reference sample after ``changes`` (a change list, parsed if need be): its mesh in
    the reference's mesh frame, its ``T_mesh_sample`` the TRUE frame (the rigid motion of its
    material), and a :class:`SampleChange` in ``.change``. Raises ValueError when nothing
    visible is left."""
    items = tuple(parse_changes(changes))
    V0 = np.asarray(reference.mesh.vertices, dtype=np.float64)
    s = MeshState(V=V0.copy(), M=V0.copy(), F=np.asarray(reference.mesh.triangles, dtype=np.int64))
    for c in items:
        T_cur = rigid_fit(s)[0] @ reference.T_mesh_sample
        _APPLY[c.kind](s, c.spec, T_cur)
        if len(s.F) == 0:
            raise ValueError(f"nothing is left of {reference.name} after {changes_json([c])}")
    T_fit, rms_mm = rigid_fit(s)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(s.V), o3d.utility.Vector3iVector(s.F.astype(np.int32))
    )
    mesh.compute_vertex_normals()
    mesh.compute_triangle_normals()
    T_truth = T_fit @ reference.T_mesh_sample
    T_truth.flags.writeable = False
    scale, axes = scale_change(s, T_fit, reference.T_mesh_sample)
    moved = any(c.kind in MOTION_KINDS for c in items)
    n_ref = len(reference.visible_points(np.eye(4)))
    n_new = len(visible_surface_points(mesh, T_view_mesh=invert_T(T_truth)))
    if n_new < MIN_VISIBLE_POINTS:
        raise ValueError(
            f"after {changes_json(list(items))} only {n_new} points of {reference.name} are "
            f"visible (fewer than {MIN_VISIBLE_POINTS}): the OCT would have nothing to track; "
            "remove less"
        )
    info = SampleChange(
        reference=reference,
        changes=items,
        material_mm=s.M,
        T_fit=T_fit,
        fit_rms_um=1000.0 * rms_mm,
        scale_change_pct=scale if moved else None,
        scale_change_axes_pct=axes if moved else None,
        volume_change_pct=100.0 * (volume(s.V, s.F) / volume(V0, _faces(reference)) - 1.0),
        visible_change_pct=100.0 * (n_new / max(n_ref, 1) - 1.0),
        # Removal leaves the material where it was: only a motion moves what is in view.
        visible_fit_error=(
            _fit_error(
                _visible_fit(mesh, s.M, T_view_mesh=invert_T(T_truth)),
                T_fit,
                reference.T_mesh_sample,
            )
            if moved
            else (0.0, 0.0)
        ),
    )
    return dataclasses.replace(
        reference, name=reference.name, mesh=mesh, T_mesh_sample=T_truth, change=info
    )


def _visible_fit(
    mesh: o3d.geometry.TriangleMesh, material_mm: FloatArray, *, T_view_mesh: FloatArray
) -> FloatArray:
    """The best rigid motion (mesh frame) of the material seen from above in this view: the
    first hits of a 10 µm grid of rays, each with its material coordinates (interpolated in
    its triangle), fitted by Kabsch."""
    _, triangles, barycentric = surface_hits(mesh, T_view_mesh=T_view_mesh, pitch_mm=0.01)
    f = np.asarray(mesh.triangles)[triangles]
    b = barycentric[:, :, None]
    V_seen = (b * np.asarray(mesh.vertices)[f]).sum(axis=1)
    M_seen = (b * material_mm[f]).sum(axis=1)
    seen = MeshState(V=V_seen, M=M_seen, F=np.zeros((0, 3), np.int64))
    return rigid_fit(seen, w=np.ones(len(V_seen)))[0]


def _fit_error(T_a: FloatArray, T_b: FloatArray, T_mesh_sample: FloatArray) -> tuple[float, float]:
    """(µm, deg) between the sample frames two rigid motions of the material put."""
    e = pose_error(T_b @ T_mesh_sample, T_a @ T_mesh_sample)
    return 1000.0 * float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def _faces(model: SampleModel) -> IntArray:
    return np.asarray(model.mesh.triangles, dtype=np.int64)


# -- the changes --------------------------------------------------------------------------


def _cut(s: MeshState, spec: Cut, T_cur: FloatArray) -> None:
    axis = "xyz".index(spec.side[1])
    sign = 1.0 if spec.side[0] == "+" else -1.0
    n = sign * T_cur[:3, axis]  # outward normal of the removed side (mesh frame)
    h = (s.V - T_cur[:3, 3]) @ n
    total = volume(s.V, s.F)
    lo, hi = float(h.min()), float(h.max())
    for _ in range(50):  # the removed volume grows monotonically as the plane moves in
        mid = 0.5 * (lo + hi)
        removed = 1.0 - kept_volume(s.V, s.F, h - mid, T_cur[:3, 3] + mid * n) / total
        lo, hi = (lo, mid) if removed < spec.fraction else (mid, hi)
    clip_state(s, h - 0.5 * (lo + hi))


def _shrink(s: MeshState, spec: Shrink, T_cur: FloatArray) -> None:
    c = centroid(s)
    s.V = c + (1.0 - spec.pct / 100.0) * (s.V - c)


def _scale(s: MeshState, spec: Scale, T_cur: FloatArray) -> None:
    c, R = centroid(s), T_cur[:3, :3]
    A = R @ np.diag(1.0 + np.asarray(spec.pct) / 100.0) @ R.T
    s.V = c + (s.V - c) @ A.T


def _deform(s: MeshState, spec: Deform, T_cur: FloatArray) -> None:
    # Random Fourier features of a Gaussian-covariance field: smooth on the scale of the
    # correlation length, different for each seed.
    rng = np.random.default_rng(spec.seed)
    n_modes = 96
    omega = rng.normal(scale=1.0 / spec.correlation_mm, size=(n_modes, 3))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=n_modes)
    amp = rng.normal(size=(n_modes, 3))
    d = np.cos(s.V @ omega.T + phase) @ amp
    # A deformation, not a move of the whole: take out the field's rigid part (its mean and,
    # to first order, its best-fit rotation ω × r), so that the amplitude is all non-rigid.
    w = weights(s)
    d -= (w[:, None] * d).sum(axis=0) / w.sum()
    r = s.V - (w[:, None] * s.V).sum(axis=0) / w.sum()
    inertia = (w * (r**2).sum(axis=1)).sum() * np.eye(3) - (r * w[:, None]).T @ r
    omega_rigid = np.linalg.solve(inertia, (w[:, None] * np.cross(r, d)).sum(axis=0))
    d -= np.cross(omega_rigid, r)
    rms = np.sqrt((w * (d**2).sum(axis=1)).sum() / w.sum())
    s.V = s.V + d * (spec.amplitude_um / 1000.0 / rms)


def _erode(s: MeshState, spec: Erode, T_cur: FloatArray) -> None:
    depth = spec.depth_um / 1000.0
    labels = components(s.F, len(s.V))
    keep_vertex = np.ones(len(s.V), dtype=bool)
    for k in np.unique(labels[s.F[:, 0]]):
        idx = np.unique(s.F[labels[s.F[:, 0]] == k])
        Q = s.V[idx] - s.V[idx].mean(axis=0)
        thickness = np.ptp(Q @ np.linalg.eigh(Q.T @ Q)[1][:, 0]) if len(idx) > 3 else 0.0
        if thickness < 2.0 * depth:  # eroded through: the part is gone
            keep_vertex[idx] = False
    # The uncovered surface is material that was beneath: it did not move, so its material
    # coordinates are offset alike (on the material surface; equal to V when nothing moved).
    s.V = s.V - depth * vertex_normals(s.V, s.F)
    s.M = s.M - depth * vertex_normals(s.M, s.F)
    keep_faces(s, np.asarray(keep_vertex[s.F].all(axis=1)))  # F is 2-D: an array


#: Each kind's change, taking the spec of that kind (``Change.spec``).
_APPLY: dict[str, Callable[[MeshState, Any, FloatArray], None]] = {
    "cut": _cut,
    "shrink": _shrink,
    "scale": _scale,
    "deform": _deform,
    "erode": _erode,
}
