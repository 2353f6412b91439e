"""A liquid's free surface stays level under gravity while the platform under its dish tilts
(issue 21): measured on simulated volumes, the surface keeps the level's slope (not the
platform's), its height follows the dish's axis, and what lies beneath is delayed by
(n - 1) times the liquid's local thickness above each point (so the delay varies across the
field when the sample tilts with the platform and the liquid does not)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest

from server.devices.presets import ScanPreset
from server.devices.sim.artefact_covers import LevelSource
from server.devices.sim.artefacts import N_WATER, parse_artefacts
from server.devices.sim.oct import MATERIALS, Material, SimBody, SimulatedOct
from server.devices.sim.realism import RigRealism
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import make_T

F64 = npt.NDArray[np.float64]
#: Still, without the default residue: only the liquid and the tissue.
QUIET = RigRealism(vibration_um=0.0, drift_um_per_min=0.0, dc_db=0.0, fpn_lines=0)
GRID = ScanPreset("grid", (40, 8, 512), (200.0, 200.0, 6.92))
"""8 × 1.6 mm, 3.54 mm deep."""
DZ_MM = GRID.voxel_size_um[2] / 1000.0
LEVEL_DEG = 1.5
"""The base stands 1.5° off level about y: the level liquid, 1.5° off the beam, shows
bright but does not saturate the camera."""
PLATFORM_DEG = -4.0
"""The hexapod tilts the platform 4° the other way."""
LIQUID_MM, TISSUE_MM = 2.4, 1.0
"""Heights above the platform of the liquid's surface and of the immersed tissue plane."""


def R_y(deg: float) -> F64:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


FLIP = np.diag([1.0, -1.0, -1.0])  # the oct frame looks down
R_LEVEL = FLIP @ R_y(LEVEL_DEG)
T_PLATFORM = make_T(FLIP @ R_y(PLATFORM_DEG), [4.0, 0.8, 3.0])


def body(name: str, corners: list[list[float]], material: Material) -> SimBody:
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(corners), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    )
    return SimBody(name, mesh, material)


class LevelScene:
    """A platform (its mesh far out of the field: only its pose matters here), a tissue
    plane on it at ``TISSUE_MM``, and gravity's level frame ``R_LEVEL``."""

    def __init__(self) -> None:
        far = [[90.0, 90.0, 0.0], [91.0, 90.0, 0.0], [91.0, 91.0, 0.0], [90.0, 91.0, 0.0]]
        wide = [[-30.0, -30.0, 0.0], [30.0, -30.0, 0.0], [30.0, 30.0, 0.0], [-30.0, 30.0, 0.0]]
        tissue = T_PLATFORM @ make_T(np.eye(3), [0.0, 0.0, TISSUE_MM])
        self.bodies = [
            (body("platform", far, MATERIALS["tissue"]), T_PLATFORM),
            (body("tissue", wide, MATERIALS["tissue"]), tissue),
        ]

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, F64]]:
        return self.bodies

    def R_oct_level(self) -> F64:
        return R_LEVEL


def plane_depth_mm(x_mm: F64, y_mm: F64, *, normal: F64, point: F64) -> F64:
    """Oct depth under (x, y) of the plane through ``point`` with ``normal`` (oct frame)."""
    return point[2] - (normal[0] * (x_mm - point[0]) + normal[1] * (y_mm - point[1])) / normal[2]


def peak_mm(volume: npt.NDArray[np.float32], lo_mm: float, hi_mm: float) -> F64:
    """(nx, ny) intensity centroid (over the floor) of the 5 voxels about each A-scan's
    brightest return within [lo, hi) mm."""
    a, b = int(lo_mm / DZ_MM), int(hi_mm / DZ_MM)
    k = a + np.argmax(volume[..., a:b], axis=2)
    ks = np.clip(k[..., None] + np.arange(-2, 3), 0, volume.shape[2] - 1)
    w = np.maximum(np.take_along_axis(volume, ks, 2) - 1.0, 0.0)
    return ((w * (ks + 0.5)).sum(2) / w.sum(2)) * DZ_MM


def acquire(artefacts: dict) -> tuple[npt.NDArray[np.float32], SimulatedOct]:
    scanner = SimulatedOct(LevelScene(), preset=GRID, seed=3, realism="rig", rig_realism=QUIET)
    scanner.set_artefacts(parse_artefacts(artefacts))
    return scanner.acquire_linear(), scanner


def test_a_liquid_stays_level_and_delays_by_its_local_thickness() -> None:
    with_liquid, scanner = acquire({"cover": {"kind": "liquid", "z_mm": LIQUID_MM}})
    without, _ = acquire({})
    x, y = np.meshgrid(*scanner.grid_mm, indexing="ij")
    axis = T_PLATFORM[:3, 3] + T_PLATFORM[:3, 2] * LIQUID_MM  # the dish's axis at its level
    surface = plane_depth_mm(x, y, normal=R_LEVEL[:, 2], point=axis)
    tissue = plane_depth_mm(
        x, y, normal=T_PLATFORM[:3, 2], point=T_PLATFORM[:3, 3] + T_PLATFORM[:3, 2] * TISSUE_MM
    )
    # The surface: level's slope, through the dish's axis (0.6 mm down), not the platform's.
    # (Each column's median along y: a dark speckle can lose an A-scan's peak.)
    seen = peak_mm(with_liquid, 0.2, 1.3)
    assert np.abs(np.median(seen - surface, axis=1)).max() < DZ_MM
    slope = np.polyfit(x[:, 0], np.median(seen, axis=1), 1)[0]
    assert slope == pytest.approx(math.tan(math.radians(LEVEL_DEG)), abs=0.005)
    # Beneath: the tissue (tilted with the platform) delayed by (n - 1)·(its local depth
    # under the level surface): 0.33 mm on one side of the field, 0.57 on the other.
    seen_tissue = peak_mm(without, 1.3, 3.0)
    assert np.abs(np.median(seen_tissue - tissue, axis=1)).max() < DZ_MM
    shift = peak_mm(with_liquid, 1.6, 3.4) - seen_tissue
    expected = (N_WATER - 1.0) * (tissue - surface)
    assert np.ptp(expected) > 0.2  # the thickness changes across the field
    assert np.abs(np.median(shift - expected, axis=1)).max() * 1e3 < 3.0


def test_the_rig_is_level_along_its_base_whatever_the_hexapod_does() -> None:
    rig = SimulatedRig(preset="quarter", realism="rig", seed=1)
    assert isinstance(rig, LevelSource)
    home = rig.R_oct_level()
    np.testing.assert_allclose(home, rig.T_oct_base_true[:3, :3])
    rig.hexapod.move_absolute([0.0, 0.0, 0.0, 4.0, -3.0, 10.0])
    np.testing.assert_allclose(rig.R_oct_level(), home)
