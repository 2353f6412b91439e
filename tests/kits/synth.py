"""Synthetic OCT C-scans for the pose-pipeline tests, independent of the simulator.

A scene (a platform plate, a sample, dust) is ray-cast along +z on the A-scan grid with
Open3D; each A-scan is then synthesised in log-compressed bytes with the characteristics the
real simulator has: exponential-intensity background noise (mean ~35, an upper tail), a
surface onset blurred by the 5.5 µm axial PSF (combined with the voxel box), tissue signal
decaying over hundreds of voxels with fully developed speckle (in dB a long lower tail), a
metal platform as a strong, thin return with nothing beneath, faces steeper than a cut-off
returning nothing. Log compression: ``byte = level + bytes_per_db · dB``; signal and noise
combine by ``max`` (the log of a sum, to within a few dB).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy import special
from scipy.spatial.transform import Rotation

from server.devices.interfaces import Volume
from server.devices.presets import PRESETS
from server.geometry.transforms import FloatArray, apply_T, make_T, pose_error

NONE, TISSUE, PLATFORM, DUST = 0, 1, 2, 3
"""Labels of what an A-scan's ray hit."""


@dataclasses.dataclass(frozen=True)
class Look:
    """How a material appears in the log-compressed volume."""

    surface_level: float
    """Byte value of the surface return at normal incidence (before speckle)."""
    attenuation_db_per_mm: float
    """Decay of the signal below the surface (ignored for a thin return)."""
    thin: bool
    """A metal-like return: a PSF-thin peak with nothing beneath."""
    max_incidence_deg: float
    """Faces steeper than this return nothing."""


LOOKS: dict[int, Look] = {
    TISSUE: Look(205.0, 60.0, thin=False, max_incidence_deg=75.0),
    PLATFORM: Look(242.0, 0.0, thin=True, max_incidence_deg=80.0),
    DUST: Look(225.0, 400.0, thin=False, max_incidence_deg=85.0),
}


@dataclasses.dataclass(frozen=True)
class Hits:
    """Ray-casting result on the A-scan grid: the truth a synthetic volume is made from."""

    depth_mm: FloatArray
    """(nx, ny) z of the first hit in the oct frame, NaN where none."""
    label: npt.NDArray[np.int8]
    """(nx, ny) NONE / TISSUE / PLATFORM / DUST."""
    cos_incidence: FloatArray
    """(nx, ny) |cos| of the angle between the ray and the surface normal (1 where none)."""

    def returns(self) -> npt.NDArray[np.bool_]:
        """Where the surface sends light back (hit, not too steep, inside the depth range
        is up to the caller)."""
        out = self.label != NONE
        for lab, look in LOOKS.items():
            steep = self.cos_incidence < math.cos(math.radians(look.max_incidence_deg))
            out &= ~((self.label == lab) & steep)
        return out


def grid_centres_mm(
    shape: tuple[int, int, int], voxel_size_um: tuple[float, float, float]
) -> tuple[FloatArray, FloatArray]:
    """(nx, ny) x and y of the A-scan centres in mm."""
    nx, ny, _ = shape
    x = (np.arange(nx) + 0.5) * voxel_size_um[0] / 1000.0
    y = (np.arange(ny) + 0.5) * voxel_size_um[1] / 1000.0
    return np.meshgrid(x, y, indexing="ij")


# -- meshes ---------------------------------------------------------------------------------
def blob_mesh(
    *, semi_axes_mm: tuple[float, float, float] = (1.6, 1.0, 0.5), resolution: int = 60
) -> o3d.geometry.TriangleMesh:
    """An asymmetric blob in its own frame, base at z = 0, +z up: an ellipsoid made egg-shaped
    along x (fatter at +x), bent in y and with a shoulder, so that no axis is a symmetry axis
    and the projected third moments are well away from zero."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    v = np.asarray(mesh.vertices).copy()
    a, b, c = semi_axes_mm
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    egg = 1.0 + 0.25 * x  # wider at +x
    v = np.column_stack(
        [a * x, b * y * egg + 0.25 * a * (x**2 - 0.3), c * (z + 1.0) * (1.0 + 0.15 * x + 0.1 * y)]
    )
    mesh.vertices = o3d.utility.Vector3dVector(v)
    mesh.compute_triangle_normals()
    return mesh


def disc_mesh(*, radius_mm: float = 1.5, height_mm: float = 0.3) -> o3d.geometry.TriangleMesh:
    """A flat cylinder (its top is a disc: PCA's first two axes tie), base at z = 0."""
    mesh = o3d.geometry.TriangleMesh.create_cylinder(
        radius=radius_mm, height=height_mm, resolution=96, split=1
    )
    mesh.translate((0.0, 0.0, height_mm / 2))
    mesh.compute_triangle_normals()
    return mesh


def plate_mesh(*, half_size_mm: float = 30.0) -> o3d.geometry.TriangleMesh:
    """A square at z = 0 of its frame, normal +z."""
    s = half_size_mm
    verts = np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    )
    mesh.compute_triangle_normals()
    return mesh


def transformed(mesh: o3d.geometry.TriangleMesh, T: npt.ArrayLike) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh(mesh)
    out.vertices = o3d.utility.Vector3dVector(apply_T(T, np.asarray(mesh.vertices)))
    out.compute_triangle_normals()
    return out


def cast(
    bodies: list[tuple[o3d.geometry.TriangleMesh, int]],
    shape: tuple[int, int, int],
    voxel_size_um: tuple[float, float, float],
) -> Hits:
    """Casts one ray per A-scan along +z against (mesh in the oct frame, label) bodies."""
    scene = o3d.t.geometry.RaycastingScene()
    labels = []
    for mesh, label in bodies:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        labels.append(label)
    X, Y = grid_centres_mm(shape, voxel_size_um)
    z0 = -20.0
    rays = np.zeros((X.size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), z0, 1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    hit = np.isfinite(t)
    lut = np.array([*labels, NONE], dtype=np.int8)
    label = lut[np.where(hit, gid, len(labels))]
    cos = np.abs(ans["primitive_normals"].numpy()[:, 2]).astype(np.float64)
    return Hits(
        depth_mm=np.where(hit, z0 + t, np.nan).reshape(X.shape),
        label=label.reshape(X.shape),
        cos_incidence=np.where(hit, cos, 1.0).reshape(X.shape),
    )


# -- A-scans --------------------------------------------------------------------------------
def axial_sigma_mm(dz_mm: float, *, axial_fwhm_um: float = 5.5) -> float:
    """Std of the axial blur: the PSF combined with the voxel box (variance dz²/12)."""
    return math.hypot(axial_fwhm_um / 2.3548 / 1000.0, dz_mm / math.sqrt(12.0))


def onset_offset_mm(
    *, level: float, threshold: float, dz_mm: float, bytes_per_db: float = 2.5
) -> float:
    """Where the mean onset of a bulk surface of byte ``level`` crosses ``threshold + 0.5``,
    relative to the true surface (negative: above it, in the PSF's tail)."""
    ratio = 10.0 ** ((threshold + 0.5 - level) / (10.0 * bytes_per_db))
    return axial_sigma_mm(dz_mm) * float(special.ndtri(ratio))


def render(
    hits: Hits,
    shape: tuple[int, int, int],
    voxel_size_um: tuple[float, float, float],
    *,
    seed: int = 0,
    noise_mean: float = 35.0,
    bytes_per_db: float = 2.5,
    axial_fwhm_um: float = 5.5,
    dropout: npt.NDArray[np.bool_] | None = None,
) -> Volume:
    """A uint8 volume of ``hits`` (``dropout``: extra A-scans that return nothing)."""
    nx, ny, nz = shape
    dz_mm = voxel_size_um[2] / 1000.0
    sigma_mm = axial_sigma_mm(dz_mm, axial_fwhm_um=axial_fwhm_um)
    rng = np.random.default_rng(seed)
    # 10·log10 of an Exp(1) intensity, zero-mean in dB, tabulated (drawing by index is fast).
    u = (np.arange(1 << 16) + 0.5) / (1 << 16)
    speckle_db = (10.0 * np.log10(-np.log(u)) + 2.507).astype(np.float32)

    ok = hits.returns() & np.isfinite(hits.depth_mm)
    if dropout is not None:
        ok &= ~dropout
    level = np.zeros((nx, ny))
    for lab, look in LOOKS.items():
        sel = ok & (hits.label == lab)
        # Return ∝ cos²θ (eq. of a rough surface); in dB, times the compression slope.
        level[sel] = look.surface_level + bytes_per_db * 20.0 * np.log10(hits.cos_incidence[sel])
    zs = hits.depth_mm.ravel()
    lab_flat = np.where(ok, hits.label, NONE).ravel()
    level = level.ravel()
    zc = ((np.arange(nz) + 0.5) * dz_mm).astype(np.float32)

    out = np.empty((nx * ny, nz), np.uint8)
    chunk = max(1, (1 << 21) // nz)
    for s in range(0, nx * ny, chunk):
        e = min(s + chunk, nx * ny)
        idx = rng.integers(0, 1 << 16, size=(e - s, nz), dtype=np.uint16)
        val = speckle_db[idx]
        val *= np.float32(bytes_per_db)
        val += np.float32(noise_mean)
        hit_rows = np.flatnonzero(lab_flat[s:e] != NONE)
        if hit_rows.size:
            r = s + hit_rows
            d = (zc[None, :] - zs[r, None].astype(np.float32)) / np.float32(sigma_mm)
            sig = np.empty_like(d)
            thin = np.array([LOOKS[int(lb)].thin for lb in lab_flat[r]])
            att = np.array([LOOKS[int(lb)].attenuation_db_per_mm for lb in lab_flat[r]])
            # Bulk: a step blurred by the PSF (log Φ), decaying with depth. Thin: the PSF.
            sig[~thin] = special.log_ndtr(d[~thin]) * np.float32(10.0 / math.log(10.0))
            sig[~thin] -= (att[~thin, None] * sigma_mm * np.maximum(d[~thin], 0.0)).astype(
                np.float32
            )
            sig[thin] = -0.5 * d[thin] ** 2 * np.float32(10.0 / math.log(10.0))
            spk = speckle_db[rng.integers(0, 1 << 16, size=d.shape, dtype=np.uint16)]
            sig += spk
            sig *= np.float32(bytes_per_db)
            sig += level[r, None].astype(np.float32)
            val[hit_rows] = np.maximum(val[hit_rows], sig)
        np.clip(val, 0.0, 255.0, out=val)
        out[s:e] = (val + 0.5).astype(np.uint8)
    return Volume(
        data=out.reshape(nx, ny, nz),
        voxel_size_um=tuple(float(v) for v in voxel_size_um),  # type: ignore[arg-type]
        acquired_at=dt.datetime.now(dt.UTC),
        metadata={"source": "tests/kits/synth.py", "seed": seed},
    )


# -- scenes ---------------------------------------------------------------------------------
def platform_pose(
    *, depth_mm: float, center_xy_mm: tuple[float, float], tilt_deg: tuple[float, float] = (0, 0)
) -> FloatArray:
    """``T_oct_platform``: the plate's top at ``depth_mm`` under ``center_xy_mm``, its +z
    pointing up to the scanner (oct -z), tilted by small angles about oct x and y."""
    R = Rotation.from_euler("xy", tilt_deg, degrees=True) * Rotation.from_euler("x", 180, True)
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = [center_xy_mm[0], center_xy_mm[1], depth_mm]
    return T


@dataclasses.dataclass(frozen=True)
class Scene:
    """A synthetic scene and its truth."""

    hits: Hits
    T_oct_platform: FloatArray
    T_oct_sample_mesh: FloatArray
    """Pose of the sample mesh's own frame in the oct frame."""
    sample_mesh: o3d.geometry.TriangleMesh
    """In its own frame."""


def make_scene(
    shape: tuple[int, int, int],
    voxel_size_um: tuple[float, float, float],
    *,
    T_oct_platform: npt.ArrayLike,
    T_platform_sample: npt.ArrayLike,
    sample: o3d.geometry.TriangleMesh | None = None,
    n_dust: int = 0,
    dust_radius_mm: tuple[float, float] = (0.02, 0.05),
    seed: int = 0,
) -> Scene:
    """Platform plate + sample (+ dust particles lying on the plate, spread over the field
    of view), ray-cast on the grid."""
    rng = np.random.default_rng(seed)
    mesh = blob_mesh() if sample is None else sample
    T_op = np.asarray(T_oct_platform, dtype=np.float64)
    T_os = T_op @ np.asarray(T_platform_sample, dtype=np.float64)
    bodies = [(transformed(plate_mesh(), T_op), PLATFORM), (transformed(mesh, T_os), TISSUE)]
    fov = np.array(shape[:2]) * np.array(voxel_size_um[:2]) / 1000.0
    T_po = np.linalg.inv(T_op)
    for _ in range(n_dust):
        r = float(rng.uniform(*dust_radius_mm))
        centre_oct = np.array([*(rng.uniform(0.05, 0.95, 2) * fov), 0.0])
        centre_plat = apply_T(T_po, centre_oct[None])[0]
        centre_plat[2] = r * 0.8  # resting on the plate
        ball = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=8)
        ball.translate(centre_plat)
        bodies.append((transformed(ball, T_op), DUST))
    return Scene(
        hits=cast(bodies, shape, voxel_size_um),
        T_oct_platform=T_op,
        T_oct_sample_mesh=T_os,
        sample_mesh=mesh,
    )


def plane_hits(
    shape: tuple[int, int, int],
    voxel_size_um: tuple[float, float, float],
    *,
    depth_mm: float,
    slope: tuple[float, float] = (0.0, 0.0),
    label: int = TISSUE,
) -> Hits:
    """A plane z = depth + sx·(x - cx) + sy·(y - cy) over the whole grid (c: grid centre)."""
    X, Y = grid_centres_mm(shape, voxel_size_um)
    cx, cy = X.mean(), Y.mean()
    z = depth_mm + slope[0] * (X - cx) + slope[1] * (Y - cy)
    cos = np.full(X.shape, 1.0 / math.sqrt(1.0 + slope[0] ** 2 + slope[1] ** 2))
    return Hits(depth_mm=z, label=np.full(X.shape, label, np.int8), cos_incidence=cos)


# -- helpers shared by the tests --------------------------------------------------------------
def pose_errors(T_true: npt.ArrayLike, T_est: npt.ArrayLike) -> tuple[float, float]:
    """(translation error in µm, rotation error in degrees) of an estimated pose."""
    e = pose_error(T_true, T_est)
    return float(np.linalg.norm(e[:3]) * 1000.0), float(np.linalg.norm(e[3:]))


def random_motion(
    rng: np.random.Generator, *, max_deg: float, max_mm: float, about: npt.ArrayLike
) -> FloatArray:
    """A rotation (random axis, 30-100 % of max_deg) about ``about``, then a translation."""
    c = np.asarray(about, dtype=np.float64)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.deg2rad(rng.uniform(0.3, 1.0) * max_deg) * axis).as_matrix()
    t = rng.normal(size=3)
    t *= rng.uniform(0.3, 1.0) * max_mm / np.linalg.norm(t)
    return make_T(R, c - R @ c + t)


#: A 20 µm grid around the blob (the paper's lateral pitch) for the cloud-level tests.
CLOUD_SHAPE, CLOUD_VOXEL = (220, 180, 512), (20.0, 20.0, 6.92)
T_OP_CLOUD = platform_pose(depth_mm=2.5, center_xy_mm=(2.2, 1.8))
_T_PS_CLOUD = make_T(Rotation.from_euler("z", 10, degrees=True).as_matrix())
_BLOB = blob_mesh()


def blob_cloud(T_delta: npt.ArrayLike = np.eye(4), *, cut_x_mm: float | None = None) -> FloatArray:
    """Noise-free visible surface points of the blob moved by ``T_delta`` (oct frame),
    re-sampled on the grid; ``cut_x_mm``: without its part beyond x (blob frame), as a
    sample that lost a piece."""
    T_mesh = np.asarray(T_delta, dtype=np.float64) @ T_OP_CLOUD @ _T_PS_CLOUD
    hits = cast([(transformed(_BLOB, T_mesh), TISSUE)], CLOUD_SHAPE, CLOUD_VOXEL)
    ok = hits.returns()
    X, Y = grid_centres_mm(CLOUD_SHAPE, CLOUD_VOXEL)
    P = np.column_stack([X[ok], Y[ok], hits.depth_mm[ok]])
    if cut_x_mm is not None:
        P = P[apply_T(np.linalg.inv(T_mesh), P)[:, 0] < cut_x_mm]
    return P


def quarter_volume(
    *, T_platform_sample: npt.ArrayLike, depth_mm: float = 2.8, seed: int = 0, n_dust: int = 0
) -> tuple[Scene, Volume]:
    """The blob on a tilted platform, a C-scan at the quarter preset's grid."""
    shape, vs = PRESETS["quarter"].shape, PRESETS["quarter"].voxel_size_um
    T_op = platform_pose(depth_mm=depth_mm, center_xy_mm=(4.0, 4.5), tilt_deg=(0.8, -0.5))
    scene = make_scene(
        shape,
        vs,
        T_oct_platform=T_op,
        T_platform_sample=T_platform_sample,
        n_dust=n_dust,
        seed=seed,
    )
    return scene, render(scene.hits, shape, vs, seed=seed)
