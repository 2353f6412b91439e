"""Mesh of the hexapod's moving platform top, the sample holder the OCT sees from above.

An anodised plate whose top surface is the plane z = 0 of its frame (+z up), with the
clutter a segmentation must cope with: a grid of M3 tapped through-holes (rays fall into
them and return nothing within the depth range), dust particles and fibres of tens of µm
lying on it, and a strip of tape (a slightly raised region). Deterministic from a seed.
``make_platform_body``: the mesh as the simulated scanner's body (its materials per region).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial.transform import Rotation

from server.devices.sim.oct_model import MATERIALS, SimBody

#: Triangle regions of the platform mesh (``SimBody.triangle_region``).
REGION_PLATE, REGION_DUST, REGION_TAPE = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class PlatformSpec:
    """Dimensions of the platform top and its clutter."""

    hole_pitch_mm: float = 6.0
    """M3 holes on a square grid of this pitch, none at the centre (it lies between four)."""
    holes_per_side: int = 6
    """Holes per row; the holed block is ``holes_per_side · pitch`` wide (36 mm)."""
    border_mm: float = 2.0
    """Plain rim around the holed block (plate 40 x 40 mm)."""
    thickness_mm: float = 5.0
    """Plate thickness: the holes' far ends lie well below the 3.5 mm depth range."""
    hole_diameter_mm: float = 2.6
    """Visible diameter of an M3 tapped hole at the surface (between minor and major)."""
    hole_segments: int = 48
    """Polygon sides per hole (chord error 3 µm)."""
    dust_per_mm2: float = 0.3
    """Dust particles per mm² (about 20 in an 8 x 9 mm field of view)."""
    dust_radius_um: tuple[float, float] = (5.0, 25.0)
    """Particle radius range (log-uniform)."""
    fibres: int = 25
    """Lint fibres lying on the plate."""
    tape_width_mm: float = 5.0
    tape_thickness_mm: float = 0.06
    """A strip of polyimide tape: 60 µm proud of the plate."""


def platform_mesh(
    *,
    seed: int = 0,
    spec: PlatformSpec = PlatformSpec(),
) -> tuple[o3d.geometry.TriangleMesh, npt.NDArray[np.int32]]:
    """The platform mesh (mm, platform frame) and its per-triangle region."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)))
    parts: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], int]] = []
    parts.append((*_plate(spec), REGION_PLATE))
    parts.append((*_tape(spec, rng), REGION_TAPE))
    for v, f in _dust(spec, rng):
        parts.append((v, f, REGION_DUST))
    vertices, triangles, regions, base = [], [], [], 0
    for v, f, region in parts:
        vertices.append(v)
        triangles.append(f + base)
        regions.append(np.full(len(f), region, dtype=np.int32))
        base += len(v)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.concatenate(vertices)),
        o3d.utility.Vector3iVector(np.concatenate(triangles).astype(np.int32)),
    )
    mesh.compute_triangle_normals()
    return mesh, np.concatenate(regions)


def hole_centres_mm(spec: PlatformSpec = PlatformSpec()) -> npt.NDArray[np.float64]:
    """(n, 2) x, y of the hole centres in the platform frame."""
    c = (np.arange(spec.holes_per_side) - (spec.holes_per_side - 1) / 2.0) * spec.hole_pitch_mm
    x, y = np.meshgrid(c, c, indexing="ij")
    return np.stack([x.ravel(), y.ravel()], axis=1)


def _plate(spec: PlatformSpec) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Top and bottom faces (one tile per hole, a square ring around a polygon), the hole
    walls, the rim and the sides. Outward normals (counter-clockwise seen from outside)."""
    h = spec.hole_pitch_mm / 2.0
    r = spec.hole_diameter_mm / 2.0
    n = spec.hole_segments - spec.hole_segments % 8  # a multiple of 8 puts points on corners
    a = 2.0 * math.pi * np.arange(n) / n
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    square = ring / np.max(np.abs(ring), axis=1, keepdims=True) * h  # radial projection
    z_bot = -spec.thickness_mm
    verts: list[npt.NDArray[np.float64]] = []
    faces: list[npt.NDArray[np.int64]] = []
    count = 0

    def add(v: npt.NDArray[np.float64], f: npt.NDArray[np.int64]) -> None:
        nonlocal count
        verts.append(v)
        faces.append(f + count)
        count += len(v)

    k = np.arange(n)
    k1 = (k + 1) % n
    # Vertex blocks per tile: circle top, square top, circle bottom, square bottom.
    quad_top = np.concatenate([np.stack([k, n + k1, k1], 1), np.stack([k, n + k, n + k1], 1)])
    quad_bot = quad_top[:, ::-1] + 2 * n
    wall = np.concatenate(
        [np.stack([k, k1, 2 * n + k1], 1), np.stack([k, 2 * n + k1, 2 * n + k], 1)]
    )
    for cx, cy in hole_centres_mm(spec):
        c = np.array([cx, cy])
        xy = np.concatenate([c + r * ring, c + square])
        top = np.column_stack([xy, np.zeros(2 * n)])
        bot = np.column_stack([xy, np.full(2 * n, z_bot)])
        add(np.concatenate([top, bot]), np.concatenate([quad_top, quad_bot, wall]))
    # Rim: four strips between the holed block and the plate's edge, top and bottom.
    inner = h * spec.holes_per_side
    outer = inner + spec.border_mm
    for z, flip in ((0.0, False), (z_bot, True)):
        for rot in range(4):
            R = Rotation.from_euler("z", 90.0 * rot, degrees=True).as_matrix()[:2, :2]
            q = np.array([[-outer, inner], [outer, inner], [outer, outer], [-outer, outer]])
            q = q @ R.T
            tri = np.array([[0, 1, 2], [0, 2, 3]])
            if rot % 2 == 1:  # trim the overlap at the corners to the side strips
                q = np.array([[-inner, inner], [inner, inner], [inner, outer], [-inner, outer]])
                q = q @ R.T
            add(np.column_stack([q, np.full(4, z)]), tri[:, ::-1] if flip else tri)
    # Sides of the plate.
    corners = np.array([[-outer, -outer], [outer, -outer], [outer, outer], [-outer, outer]])
    for s in range(4):
        p, q = corners[s], corners[(s + 1) % 4]
        v = np.array([[*p, z_bot], [*q, z_bot], [*q, 0.0], [*p, 0.0]])
        add(v, np.array([[0, 1, 2], [0, 2, 3]]))
    return np.concatenate(verts), np.concatenate(faces)


def _tape(
    spec: PlatformSpec, rng: np.random.Generator
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """A strip across the plate, 3-7 mm off its centre at a random angle, so that it is
    sometimes in a field of view centred on the platform and sometimes not."""
    half = spec.hole_pitch_mm * spec.holes_per_side / 2.0 + spec.border_mm
    box = o3d.geometry.TriangleMesh.create_box(
        2.0 * half, spec.tape_width_mm, spec.tape_thickness_mm
    )
    v = np.asarray(box.vertices) - [half, spec.tape_width_mm / 2.0, 0.0]
    angle = rng.uniform(0.0, 180.0)
    offset = rng.uniform(3.0, 7.0) * rng.choice([-1.0, 1.0])
    v[:, 1] += offset
    v = v @ Rotation.from_euler("z", angle, degrees=True).as_matrix().T
    return v, np.asarray(box.triangles, dtype=np.int64)


def _dust(
    spec: PlatformSpec, rng: np.random.Generator
) -> list[tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]]:
    """Jittered icosahedra (particles) and thin hexagonal cylinders (fibres) on the top."""
    half = spec.hole_pitch_mm * spec.holes_per_side / 2.0 + spec.border_mm
    holes = hole_centres_mm(spec)
    r_hole = spec.hole_diameter_mm / 2.0
    ico = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0)
    ico_v, ico_f = np.asarray(ico.vertices), np.asarray(ico.triangles, dtype=np.int64)
    ico_v = ico_v / np.linalg.norm(ico_v, axis=1, keepdims=True)  # Open3D's "radius" is not
    out = []
    n = rng.poisson(spec.dust_per_mm2 * (2.0 * half) ** 2)
    lo, hi = (math.log(x / 1000.0) for x in spec.dust_radius_um)
    for _ in range(n):
        xy = rng.uniform(-half, half, 2)
        if np.min(np.linalg.norm(holes - xy, axis=1)) < r_hole + 0.05:
            continue  # it would fall into the hole
        radius = math.exp(rng.uniform(lo, hi))
        jitter = np.clip(1.0 + 0.15 * rng.standard_normal(ico_v.shape), 0.7, 1.3)
        shape = ico_v * rng.uniform(0.7, 1.3, 3) * jitter  # irregular, not a sphere
        v = shape @ Rotation.random(random_state=rng).as_matrix().T * radius
        v[:, :2] += xy
        v[:, 2] -= v[:, 2].min() + 0.2 * radius  # resting on the plate, slightly sunk in
        out.append((v, ico_f))
    for _ in range(spec.fibres):
        radius = rng.uniform(0.005, 0.012)
        length = rng.uniform(0.3, 2.0)
        cyl = o3d.geometry.TriangleMesh.create_cylinder(radius, length, resolution=6, split=1)
        v = np.asarray(cyl.vertices)
        # Lay the fibre flat (axis along x), on the plate, at a random heading.
        v = (
            v
            @ Rotation.from_euler("yz", [90.0, rng.uniform(0.0, 360.0)], degrees=True).as_matrix().T
        )
        v += [*rng.uniform(-half + 1.0, half - 1.0, 2), radius]
        out.append((v, np.asarray(cyl.triangles, dtype=np.int64)))
    return out


def make_platform_body(*, seed: int = 0) -> SimBody:
    """The hexapod's moving platform top as seen from above: an anodised plate whose top is
    the plane z = 0 of its frame (+z up), with M3 tapped holes, dust, fibres and a strip of
    tape (``platform_model.platform_mesh``). Deterministic from the seed."""
    mesh, region = platform_mesh(seed=seed)
    extra = {REGION_DUST: MATERIALS["dust"], REGION_TAPE: MATERIALS["tape"]}
    return SimBody(
        name="platform",
        mesh=mesh,
        material=MATERIALS["platform"],
        region_materials=tuple(extra[r] for r in sorted(extra)),
        triangle_region=region,
    )
