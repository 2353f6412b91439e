"""Parameters of the simulated OCT scanner (SPEC §4): the materials' optics, the physics of
the image model and the scanner's timing. The scanner itself is ``oct.py``; what it
sees (``SimBody``, ``SceneSource``) and what its rays hit (``RayHits``) are here, beside the
optics, so that its ``rig`` parts (``rig_scan``, ``ascan``) read them without importing it."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import numpy.typing as npt
import open3d as o3d

#: A seed as numpy's ``SeedSequence`` takes it and gives its entropy back: an int, or a
#: sequence of ints (a session's entropy, which its coarser patterns and windows share).
Seed = int | Sequence[int]


@dataclasses.dataclass(frozen=True)
class Material:
    """Optical properties of a body's surface and bulk at 1325 nm, as the model uses them."""

    name: str
    surface_reflectance_db: float
    """Peak of the surface return at normal incidence, dB above the noise floor's mean. It is
    the interface's reflection, one reflector per A-scan: it is blurred but not speckled."""
    attenuation_per_mm: float
    """Intensity attenuation coefficient μ (signal ∝ exp(-2 μ d) at depth d below the
    surface, out and back): tissue a few mm⁻¹, metal or anodised platform very high."""
    bulk_backscatter_db: float
    """Sub-surface scattering level just below the surface, dB above the noise floor (mean of
    a fully developed speckle)."""
    incidence_exponent: float
    """m in return ∝ cos(θ)^m, θ = angle between the ray and the surface normal: small for a
    rough, diffuse surface, large for a smooth, specular one."""
    max_incidence_deg: float
    """Faces steeper than this return nothing."""


# Levels suit OctPhysics' display window (-10..60 dB re the floor); attenuation as in the OCT
# literature at 1300 nm (skin and soft tissue μ ≈ 2-5 mm⁻¹). They are modelling choices.
MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("tissue", 35.0, 3.0, 25.0, 2.0, 80.0),
        # Woody grape stem: rougher (diffuse) and more scattering than soft tissue.
        Material("plant", 38.0, 4.0, 28.0, 1.5, 82.0),
        # Insect cuticle: smooth and bright (n ≈ 1.56), little bulk scattering.
        Material("chitin", 45.0, 3.0, 15.0, 4.0, 75.0),
        # Anodised aluminium: a strong surface return, no penetration, fairly specular.
        Material("platform", 48.0, 200.0, 20.0, 6.0, 60.0),
        Material("dust", 30.0, 15.0, 22.0, 1.0, 85.0),
        # Polyimide tape, 60 µm on metal: one nearest hit is modelled, so a high attenuation
        # stands in for the thin layer (its signal is gone ~0.1 mm down).
        Material("tape", 34.0, 20.0, 20.0, 2.0, 80.0),
    )
}


@dataclasses.dataclass(frozen=True)
class OctPhysics:
    """Parameters of the scanner model. Intensities are in units of the noise floor's mean."""

    axial_resolution_um: float = 5.5
    """Axial PSF FWHM (intensity), paper III-A (Telesto-II)."""
    noise_floor_db: float = 0.0
    """Level of the noise floor's mean on the display's dB scale."""
    display_min_db: float = -10.0
    """dB mapped to byte 0: 10 dB under the floor, so the background shows as grainy dark
    grey (mean byte ≈ 29; the 10 % of noise voxels under -10 dB clip to 0), as on the device."""
    display_max_db: float = 60.0
    """dB mapped to byte 255: a 70 dB display range (3.64 bytes/dB), which keeps the
    brightest returns (a metal surface, ~48 dB over the floor) below saturation."""
    rolloff_db_per_mm: float = 2.0
    """Sensitivity roll-off with depth below z = 0 (zero delay at the volume's top); a
    typical SD-OCT figure, a modelling choice (linear in dB, so it factors per A-scan)."""
    ray_start_z_mm: float = -50.0
    """Rays start this far above the volume, so bodies above z = 0 still shadow."""
    cast_chunks: int = 8
    """``cast_rays`` holds the GIL: cast in this many chunks so other threads can run."""
    table_length: int = 1 << 22
    """Most samples in the precomputed noise and speckle tables (random windows of them are
    drawn per A-scan); smaller volumes use smaller tables."""
    window_margin_db: float = 10.0
    """A signal window ends where the mean signal is this far below the noise floor."""
    subvoxel_phases: int = 32
    """Sub-voxel surface positions the mean profiles are tabulated at (dz/32 ≤ 0.1 µm)."""


@dataclasses.dataclass(frozen=True)
class ScanTiming:
    """How long the scanner takes over a raster of A-scans: ny B-scans of nx A-scans (x is the
    fast axis), each B-scan followed by the fast mirror's fly-back."""

    line_rate_hz: float = 76_000.0
    """A-scan rate: the Telesto-II's 76 kHz (paper III-A)."""
    flyback_s: float = 1.0 / 76_000.0
    """Dead time per B-scan while the fast mirror returns: one line period (13 µs). The paper
    gives 2.37 s for its 400 x 450 volume, and its 180 000 A-scans alone take 2.368 s at
    76 kHz: the figure leaves at most ~15 µs per B-scan, so this rig hides its fly-back in
    about one line period; the full preset takes 2.374 s. A galvanometer that steps back in
    0.1–0.5 ms (a few % of a 5.3 ms B-scan) would add 0.05–0.2 s: set it to model one."""

    def acquisition_s(self, shape: Sequence[int]) -> float:
        """Seconds to acquire a C-scan of ``shape`` (nx, ny, ...)."""
        nx, ny = int(shape[0]), int(shape[1])
        return ny * (nx / self.line_rate_hz + self.flyback_s)


#: The paper's scanner (Thorlabs Telesto-II at 76 kHz).
TELESTO_II = ScanTiming()


@dataclasses.dataclass(frozen=True, eq=False)
class SimBody:
    """A rigid body the scanner can see. Compared and cached by identity."""

    name: str
    mesh: o3d.geometry.TriangleMesh
    """Triangle mesh in the body's own frame, mm. Scanners cache its ray-casting scene:
    make a new body rather than edit the mesh in place."""
    material: Material
    """Material of every triangle, unless ``triangle_region`` says otherwise."""
    region_materials: tuple[Material, ...] = ()
    """Further materials, for bodies made of several (a platform with dust and tape)."""
    triangle_region: npt.NDArray[np.int32] | None = None
    """Per triangle: 0 = ``material``, i ≥ 1 = ``region_materials[i - 1]``."""

    def material_of(self, region: int) -> Material:
        return self.material if region == 0 else self.region_materials[region - 1]


class SceneSource(Protocol):
    """What the scanner looks at (implemented by the simulated rig)."""

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, npt.NDArray[np.float64]]]:
        """Each body with its TRUE pose ``T_oct_body`` (4x4, mm)."""
        ...


@dataclasses.dataclass(frozen=True)
class RayHits:
    """Ray-casting result of one acquisition (the truth the volume was made from)."""

    depth_mm: npt.NDArray[np.float64]
    """(nx, ny) z of the nearest hit in the ``oct`` frame, NaN where the ray hits nothing
    (it may be outside [0, nz·dz): such surfaces are not in the volume)."""
    body_index: npt.NDArray[np.int16]
    """(nx, ny) index into ``body_names`` of the body hit, -1 where none."""
    body_names: tuple[str, ...]
    cos_incidence: npt.NDArray[np.float32]
    """(nx, ny) |cos θ| between the ray (+z) and the surface normal, 0 where no hit."""
    material_index: npt.NDArray[np.int16]
    """(nx, ny) index into ``materials``, -1 where no hit."""
    materials: tuple[Material, ...]
    points_body_mm: npt.NDArray[np.float32] | None = None
    """(nx, ny, 3) the hit point in the hit body's own frame, when asked for (``rig``)."""
    normals_oct: npt.NDArray[np.float32] | None = None
    """(nx, ny, 3) the hit surface's normal in the oct frame, when asked for (``rig``)."""
