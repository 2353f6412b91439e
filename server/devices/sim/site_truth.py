"""The true target registration error (TRE) at a marked site (issue 23): where the material
of a site of the reference is now, against where it was.

A site is a disc (x, y in the ``oct`` frame at the reference, a radius). Its material is the
reference's visible surface within the disc, sampled by a fine grid of rays (10 µm); each
such point is a material point of the sample (its coordinates in the reference's mesh). Where
a changed sample moved it (``changes``: a deformation, a shrinkage) its position now is the
changed mesh's there: exactly (its triangle and barycentric coordinates) where the change kept
the mesh's vertices, else interpolated from the nearest material vertices; a point whose
material was cut away has none near and is left out.

The TRE of the pose the sample is at now is, per point, its position now minus its position
at the reference (oct frame): what a pathologist comparing the two volumes at the site sees.
``floor``: the rms left by the best rigid motion of the site's own material (Kabsch), which no
rigid estimate can beat.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from server.devices.sim.samples import SampleModel, surface_hits
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T

#: The rays' pitch that samples a site's surface (mm).
SITE_PITCH_MM = 0.01
#: Material vertices whose displacement a point's is interpolated from (inverse distance).
_NEIGHBOURS = 8
#: A point farther than this from every material vertex was cut away (mm): a few of the
#: procedural meshes' 50-80 µm edges.
_CUT_AWAY_MM = 0.2


@dataclasses.dataclass(frozen=True)
class SiteMaterial:
    """A site's material points at the reference."""

    points_ref_mm: FloatArray
    """(n, 3) their positions at the reference, oct frame."""
    material_mm: FloatArray
    """(n, 3) their material coordinates (the reference's mesh frame)."""
    triangles: npt.NDArray[np.int64]
    """(n,) the reference mesh's triangle each lies in …"""
    barycentric: FloatArray
    """… and its barycentric coordinates there (n, 3)."""


@dataclasses.dataclass(frozen=True)
class SiteTre:
    """The TRE of the site's material (µm)."""

    n_points: int
    rms_um: float
    p95_um: float
    """95th percentile of the points' error lengths."""
    lateral_um: float
    """rms of the error's x, y part (oct frame)."""
    depth_um: float
    """rms of its z part."""
    floor_um: float
    """rms after the best rigid motion of the site's own material."""

    def to_json(self) -> dict[str, float | int]:
        return {
            "site_n_points": self.n_points,
            "site_tre_rms_um": self.rms_um,
            "site_tre_p95_um": self.p95_um,
            "site_tre_lateral_um": self.lateral_um,
            "site_tre_depth_um": self.depth_um,
            "site_tre_floor_um": self.floor_um,
        }


def site_material(
    reference: SampleModel,
    T_oct_sample_ref: npt.ArrayLike,
    *,
    center_mm: tuple[float, float],
    radius_mm: float,
    pitch_mm: float = SITE_PITCH_MM,
) -> SiteMaterial:
    """The visible material of ``reference`` (its true frame at ``T_oct_sample_ref``) within
    the disc, seen from above on a ``pitch_mm`` grid."""
    T_oct_mesh = reference.T_frame_mesh(T_oct_sample_ref)
    P, tri, bary = surface_hits(reference.mesh, T_view_mesh=T_oct_mesh, pitch_mm=pitch_mm)
    inside = np.hypot(P[:, 0] - center_mm[0], P[:, 1] - center_mm[1]) <= radius_mm
    P = P[inside]
    return SiteMaterial(
        points_ref_mm=P,
        material_mm=apply_T(invert_T(T_oct_mesh), P),
        triangles=tri[inside],
        barycentric=bary[inside],
    )


def material_now(
    sample: SampleModel, site: SiteMaterial
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """(positions in ``sample``'s mesh frame (m, 3), which of the site's points are left
    (n,)): the site's material in the sample as it is now (changed or not)."""
    change = sample.change
    n = len(site.material_mm)
    if change is None:
        return site.material_mm.copy(), np.ones(n, dtype=bool)
    V = np.asarray(sample.mesh.vertices, dtype=np.float64)
    M = change.material_mm
    V_ref = np.asarray(change.reference.mesh.vertices, dtype=np.float64)
    if len(M) == len(V_ref) and np.allclose(M, V_ref):  # the vertices kept: exact
        F = np.asarray(change.reference.mesh.triangles)[site.triangles]
        return (site.barycentric[:, :, None] * V[F]).sum(axis=1), np.ones(n, dtype=bool)
    d, j = cKDTree(M).query(site.material_mm, k=_NEIGHBOURS)
    left = d[:, 0] <= _CUT_AWAY_MM
    w = 1.0 / np.maximum(d, 1e-9)
    shift = (w[:, :, None] * (V[j] - M[j])).sum(axis=1) / w.sum(axis=1)[:, None]
    return (site.material_mm + shift)[left], left


def site_tre(points_ref_mm: npt.ArrayLike, points_now_mm: npt.ArrayLike) -> SiteTre:
    """The TRE of material points at ``points_now_mm`` that were at ``points_ref_mm`` (both
    (n, 3), oct frame, mm); NaN figures for no points."""
    A = np.asarray(points_ref_mm, dtype=np.float64)
    B = np.asarray(points_now_mm, dtype=np.float64)
    if len(A) == 0:
        nan = float("nan")
        return SiteTre(0, nan, nan, nan, nan, nan)
    e = 1000.0 * (B - A)
    norm = np.linalg.norm(e, axis=1)
    return SiteTre(
        n_points=len(A),
        rms_um=float(np.sqrt(np.mean(norm**2))),
        p95_um=float(np.percentile(norm, 95)),
        lateral_um=float(np.sqrt(np.mean((e[:, :2] ** 2).sum(axis=1)))),
        depth_um=float(np.sqrt(np.mean(e[:, 2] ** 2))),
        floor_um=1000.0 * rigid_fit_rms_mm(B, A),
    )


def rigid_fit_rms_mm(source_mm: FloatArray, target_mm: FloatArray) -> float:
    """The rms distance left by the best rigid motion of ``source_mm`` onto ``target_mm``
    (Kabsch, equal weights)."""
    cs, ct = source_mm.mean(axis=0), target_mm.mean(axis=0)
    U, _, Vt = np.linalg.svd((source_mm - cs).T @ (target_mm - ct))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    R = Vt.T @ D @ U.T
    r = apply_T(make_T(R, ct - R @ cs), source_mm) - target_mm
    return float(np.sqrt(np.mean((r**2).sum(axis=1))))


def site_tre_now(
    site: SiteMaterial, sample: SampleModel, T_oct_sample_now: npt.ArrayLike
) -> SiteTre:
    """The TRE of the site's material in ``sample`` (its true frame at ``T_oct_sample_now``)."""
    V, left = material_now(sample, site)
    now = apply_T(sample.T_frame_mesh(T_oct_sample_now), V)
    return site_tre(site.points_ref_mm[left], now)
