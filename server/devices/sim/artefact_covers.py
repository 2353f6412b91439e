"""A flat interface spanning the field (``Cover``: a coverslip, a glass dish bottom, a
liquid surface), fixed to the platform: its faces' depths per A-scan, the refraction it
brings to what lies below it and the lines its faces draw (SPEC §4, issue 21).

- **Geometry**: a glass (coverslip, dish) is a plane in the platform's frame (its top at
  z = 0, +z up), the top face at ``z_mm``, tilted by ``tilt_deg`` about the platform's y, with
  a parallel bottom face ``thickness_mm`` below; carried into the oct frame by the platform's
  true pose, so it tilts with the hexapod. A **liquid's** free surface stays level under
  gravity whatever the platform's tilt: its normal is the hexapod base's up (the base stands
  level: its z is gravity's up, ``LevelSource``), tilted by ``tilt_deg`` about the base's y
  for a base not mounted level; only its height follows the dish, the surface passing through
  the point ``z_mm`` up the platform's normal from its centre (a cylindrical dish about that
  axis keeps its volume under any plane through it).
- **Motion within a C-scan** (``offsets_mm``: vibration, ringing, creep; ``motion.py``): a
  cover rides on the platform, so each A-scan sees its faces moved as the sample is at that
  A-scan's time. A liquid too: a dish of water on a table shaken by a few µm at 10-25 Hz
  moves as one body with it (the acceleration, (2π·10 Hz)²·1.4 µm = 5.5 mm/s², is 0.06 % of
  g, far under the Faraday threshold of surface waves, and a 35 mm dish's lowest sloshing
  mode lies near 2 Hz, its node at the centre); only its surface's height moves, it stays
  level.
- **Refraction** (``refract``): the beam's optical path through the layer is n times its
  geometric path, so everything below the top face appears deeper by (n - 1)·path: a
  coverslip shifts what is under it by (1.52 - 1)·0.15 = 78 µm, a liquid by (1.33 - 1)·h,
  h the liquid above the point (33 µm per 0.1 mm). The truth stays the geometric pose.
  The signal below loses (1 - R)² per face passed, and water's absorption out and back.
- **Faces** (``face_lines``): specular, R = Fresnel at normal incidence (glass/air 4.3 %,
  water/air 2.0 %), coupled back as exp(-(2θ/θ_d)²) for a tilt θ (``RigRealism``), plus a
  weak diffuse return; a glass's bottom face appears at n·thickness under its top; its
  double bounce inside the glass (R² weaker: -27 dB) a further n·thickness down.
- **A coverslip rests on the sample** (``resting_cover``): glass cannot pass through it, so
  where the spec's ``z_mm`` (on spacers, tilted as given) would put the glass's bottom face
  below the sample's highest point, the glass lies on that point instead, lifted along its
  normal, its tilt kept (the soak's coverslips at 1.8-2.8 mm cut up to 1 mm into the 2.6-2.8
  mm fly and branch: the parts above the face were seen undelayed, those inside it partly,
  a shape no sample under a glass has).

Not modelled: the beam's lateral refraction at a tilted face (≤ 10 µm under a coverslip at
10°; tan-law under a liquid), a liquid's meniscus and its sloshing after a move,
dispersion's blur, and a layer's own scattering.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.devices.sim.artefacts import Cover
from server.devices.sim.oct_model import SimBody
from server.devices.sim.realism import RigRealism

F64 = npt.NDArray[np.float64]
#: Where the platform's top is when no platform body is in the scene (the rig's home, mm).
HOME_PLATFORM_DEPTH_MM = 3.0


@runtime_checkable
class LevelSource(Protocol):
    """A scene that knows which way is level (the simulated rig: its base stands level)."""

    def R_oct_level(self) -> F64:
        """The rotation of a level frame (its z gravity's up) in the oct frame."""
        ...


def fresnel(n: float) -> float:
    """Normal-incidence reflectance of an interface between air and index ``n``."""
    return ((n - 1.0) / (n + 1.0)) ** 2


@dataclasses.dataclass(frozen=True)
class CoverFaces:
    """A cover's faces over one acquisition's A-scans (oct frame, geometric)."""

    top_mm: F64
    """(nx, ny) depth of the top face."""
    bottom_mm: F64
    """(nx, ny) depth of the bottom face (+inf for a liquid: it fills everything below)."""
    tilt_deg: F64
    """(nx, ny) angle between the beam and the faces' normal."""


def default_T_oct_platform() -> F64:
    """The platform at the rig's home as the oct frame sees it (z flipped: oct looks down)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 180.0, degrees=True).as_matrix()
    T[2, 3] = HOME_PLATFORM_DEPTH_MM
    return T


def cover_faces(
    cover: Cover,
    *,
    T_oct_platform: F64,
    x_mm: F64,
    y_mm: F64,
    R_oct_level: F64 | None = None,
    offsets_mm: F64 | None = None,
) -> CoverFaces:
    """The depth of each face under every A-scan (x_mm, y_mm: the grid's centres).
    ``R_oct_level``: a level frame's rotation (its z gravity's up; None: the platform at the
    rig's home, whose frame is the base's), which a liquid's surface keeps; ``offsets_mm``:
    (nx, ny, 3) how far the scene stood moved at each A-scan's time beyond
    ``T_oct_platform`` (oct frame; None: not at all), which the faces follow."""
    t = math.radians(cover.tilt_deg)
    n_tilted = np.array([math.sin(t), 0.0, math.cos(t)])
    R, p0 = T_oct_platform[:3, :3], T_oct_platform[:3, 3]
    if cover.kind == "liquid":
        level = default_T_oct_platform()[:3, :3] if R_oct_level is None else R_oct_level
        n_o = level @ n_tilted
    else:
        n_o = R @ n_tilted
    X, Y = np.meshgrid(np.asarray(x_mm, float), np.asarray(y_mm, float), indexing="ij")
    nz = n_o[2] if abs(n_o[2]) > 1e-9 else 1e-9

    moved: F64 | float = 0.0
    if offsets_mm is not None:  # each A-scan's plane through p moved by its own offset
        o = np.asarray(offsets_mm, dtype=np.float64)
        moved = o[..., 2] + (n_o[0] * o[..., 0] + n_o[1] * o[..., 1]) / nz

    def depth(p: F64) -> F64:
        """The plane through ``p`` (oct frame) with normal ``n_o``, under each A-scan."""
        return p[2] - (n_o[0] * (X - p[0]) + n_o[1] * (Y - p[1])) / nz + moved

    if cover.kind == "liquid":  # level, through the dish's axis at its height
        top = depth(p0 + R[:, 2] * cover.top_mm)
        bottom = np.full_like(top, np.inf)
    else:
        top = depth(p0 + R @ (cover.top_mm * n_tilted))
        bottom = depth(p0 + R @ ((cover.top_mm - cover.thickness_mm) * n_tilted))
    angle = math.degrees(math.acos(min(1.0, abs(float(n_o[2])))))
    return CoverFaces(top_mm=top, bottom_mm=bottom, tilt_deg=np.full_like(top, angle))


def resting_cover(
    cover: Cover,
    *,
    T_oct_platform: F64,
    bodies: Sequence[tuple[SimBody, F64]],
    x_mm: F64,
    y_mm: F64,
) -> Cover:
    """``cover`` as it lies over the sample: a coverslip whose bottom face would cut into a
    body on the platform (``bodies``' meshes at their oct poses, the platform's own excluded;
    their vertices within the field, ``x_mm`` and ``y_mm`` the grid's centres, which the glass
    spans) raised along its normal to rest on the highest of them; anything else as given."""
    if cover.kind != "coverslip":
        return cover
    t = math.radians(cover.tilt_deg)
    n_tilted = np.array([math.sin(t), 0.0, math.cos(t)])
    T_platform_oct = np.linalg.inv(np.asarray(T_oct_platform, dtype=np.float64))
    x, y = np.asarray(x_mm, dtype=np.float64), np.asarray(y_mm, dtype=np.float64)
    top = cover.top_mm
    for body, T_oct_body in bodies:
        if body.name == "platform":
            continue
        T = np.asarray(T_oct_body, dtype=np.float64)
        V = np.asarray(body.mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        inside = (V[:, 0] >= x.min()) & (V[:, 0] <= x.max())
        inside &= (V[:, 1] >= y.min()) & (V[:, 1] <= y.max())
        if not inside.any():
            continue
        V = V[inside] @ T_platform_oct[:3, :3].T + T_platform_oct[:3, 3]
        top = max(top, float(np.max(V @ n_tilted)) + cover.thickness_mm)
    return cover if top == cover.top_mm else cover.model_copy(update={"z_mm": top})


def refract(depth_mm: F64, faces: CoverFaces, cover: Cover, realism: RigRealism) -> tuple[F64, F64]:
    """(optical depth, signal change in dB) of hits at geometric ``depth_mm`` (NaN: none)
    seen through the cover: deeper by (n - 1) times the path inside the layer, weaker by
    the faces passed (out and back) and, under a liquid, by water's absorption."""
    z = np.asarray(depth_mm, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        path = np.clip(z - faces.top_mm, 0.0, faces.bottom_mm - faces.top_mm)
    path = np.nan_to_num(path, nan=0.0)
    below_top = path > 0.0
    r = fresnel(cover.index)
    face_db = 20.0 * math.log10(1.0 - r)  # one face, out and back
    with np.errstate(invalid="ignore"):
        below_bottom = np.nan_to_num(z, nan=-np.inf) > faces.bottom_mm
    loss = np.where(below_top, face_db, 0.0) + np.where(below_bottom, face_db, 0.0)
    if cover.kind == "liquid":
        mu = realism.water_absorption_per_mm
        loss = loss - 10.0 * math.log10(math.e) * 2.0 * mu * path
    return z + (cover.index - 1.0) * path, loss


@dataclasses.dataclass(frozen=True)
class FaceLine:
    """One line a cover draws: per A-scan its optical depth and level (dB over the nominal
    floor, before the session's brightness, focus and roll-off)."""

    name: str
    depth_mm: F64
    level_db: F64


def face_lines(faces: CoverFaces, cover: Cover, realism: RigRealism) -> list[FaceLine]:
    """The top face, and a glass's bottom face and its double bounce."""
    r = fresnel(cover.index)
    coupling = np.exp(-((2.0 * faces.tilt_deg / realism.beam_divergence_deg) ** 2))
    specular = realism.reflector_db + 10.0 * np.log10(r * coupling + 1e-30)
    diffuse = 10.0 ** (realism.interface_diffuse_db / 10.0)
    top_db = 10.0 * np.log10(10.0 ** (specular / 10.0) + diffuse)
    out = [FaceLine("top", faces.top_mm, top_db)]
    if cover.kind != "liquid":
        gap = cover.index * (faces.bottom_mm - faces.top_mm)
        through = 20.0 * math.log10(1.0 - r)  # the top face passed out and back
        bottom_db = top_db + through
        out.append(FaceLine("bottom", faces.top_mm + gap, bottom_db))
        ghost_db = specular + through + 20.0 * math.log10(r)  # two more reflections inside
        out.append(FaceLine("double bounce", faces.top_mm + 2.0 * gap, ghost_db))
    return out
