"""The OCT simulator: surface depth, speckle statistics, incidence, field-of-view clipping,
reproducibility and the platform model (SPEC §4)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from server.devices.interfaces import OctScanner
from server.devices.presets import PRESETS, ScanPreset
from server.devices.sim.oct import (
    MATERIALS,
    Material,
    OctPhysics,
    SimBody,
    SimulatedOct,
    make_platform_body,
)
from server.devices.sim.platform_model import (
    REGION_DUST,
    REGION_PLATE,
    REGION_TAPE,
    PlatformSpec,
    hole_centres_mm,
)
from server.geometry.transforms import make_T

PHYSICS = OctPhysics()
TISSUE = MATERIALS["tissue"]
#: The paper's axial pitch on a small lateral grid.
FINE = ScanPreset("fine", (30, 25, 256), (40.0, 40.0, 3.46))
QUARTER = PRESETS["quarter"]
#: Background noise stays under this: Exp(1) intensity passes 15 dB with p = exp(-31.6).
NOISE_MAX_DB = 15.0


class Scene:
    def __init__(self, *bodies: tuple[SimBody, npt.NDArray[np.float64]]) -> None:
        self.bodies = list(bodies)

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, npt.NDArray[np.float64]]]:
        return self.bodies


def plane(
    material: Material = TISSUE,
    x_mm: tuple[float, float] = (-30.0, 30.0),
    y_mm: tuple[float, float] = (-30.0, 30.0),
) -> SimBody:
    """A rectangle at z = 0 of its frame."""
    (x0, x1), (y0, y1) = x_mm, y_mm
    v = [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    )
    return SimBody(f"plane-{material.name}", mesh, material)


def byte_of_db(db: float) -> int:
    """The byte the scanner's log compression gives a level of ``db`` over the floor."""
    lo, hi = PHYSICS.display_min_db, PHYSICS.display_max_db
    return round((db + PHYSICS.noise_floor_db - lo) * 255.0 / (hi - lo))


def first_run(data: npt.NDArray[np.uint8], threshold: int, run: int = 2) -> npt.NDArray[np.int64]:
    """Per A-scan, the first voxel that starts ``run`` consecutive voxels ≥ threshold; -1
    where none (a tiny threshold-with-a-run surface detector)."""
    above = data >= threshold
    ok = above[..., : above.shape[-1] - run + 1].copy()
    for r in range(1, run):
        ok &= above[..., r : above.shape[-1] - run + 1 + r]
    k = np.argmax(ok, axis=-1)
    return np.where(ok.any(axis=-1), k, -1)


def centres_mm(preset: ScanPreset) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    nx, ny, _ = preset.shape
    x = (np.arange(nx) + 0.5) * preset.voxel_size_um[0] / 1000.0
    y = (np.arange(ny) + 0.5) * preset.voxel_size_um[1] / 1000.0
    return np.meshgrid(x, y, indexing="ij")


def surface_threshold(material: Material, cos: float, z_mm: float, margin_db: float) -> int:
    """``margin_db`` under the expected surface return (incidence and roll-off included)."""
    level = material.surface_reflectance_db + 10.0 * material.incidence_exponent * math.log10(cos)
    return byte_of_db(level - PHYSICS.rolloff_db_per_mm * z_mm - margin_db)


def test_implements_the_scanner_protocol() -> None:
    scanner = SimulatedOct(Scene(), preset=FINE)
    assert isinstance(scanner, OctScanner)
    assert scanner.simulated
    assert scanner.name == "simulated"
    assert scanner.connected
    volume = scanner.acquire()
    assert volume.data.dtype == np.uint8
    assert volume.shape == FINE.shape == scanner.shape
    assert volume.voxel_size_um == FINE.voxel_size_um
    # An empty scene is background noise only: nothing near a surface level.
    assert volume.data.max() < byte_of_db(15.0)


# Margin under the surface return: on the paper's 3.46 µm pitch the 5.5 µm PSF spans two
# voxels, so a one-voxel onset needs a threshold near the peak; a 13.8 µm voxel holds the
# whole return. Thresholds 20 dB or more over the floor need no run: noise gets there
# with p = exp(-100).
@pytest.mark.parametrize(("preset", "margin_db"), [(FINE, 3.0), (QUARTER, 10.0)])
def test_flat_plane_depth_within_one_voxel(preset: ScanPreset, margin_db: float) -> None:
    z0 = 0.4321
    scanner = SimulatedOct(Scene((plane(), make_T(t=[0.0, 0.0, z0]))), preset=preset)
    volume = scanner.acquire()
    dz = preset.voxel_size_um[2] / 1000.0
    k = first_run(volume.data, surface_threshold(TISSUE, 1.0, z0, margin_db), run=1)
    assert np.all(k >= 0)
    assert np.max(np.abs((k + 0.5) * dz - z0)) <= dz
    hits = scanner.last_hits
    assert hits is not None
    np.testing.assert_allclose(hits.depth_mm, z0, atol=1e-5)
    assert set(np.unique(hits.body_index)) == {0}
    # Attenuation: the bulk fades with depth (median of 20 voxels, all A-scans).
    k0 = int(z0 / dz)
    near = np.median(volume.data[..., k0 + 3 : k0 + 23])
    deep = np.median(volume.data[..., k0 + 60 : k0 + 80])
    assert near > deep + byte_of_db(3.0) - byte_of_db(0.0)


def test_tilted_plane_depth_within_one_voxel() -> None:
    tilt_deg, z0 = 12.0, 0.45
    X, _ = centres_mm(FINE)
    xc = FINE.fov_mm[0] / 2
    R = Rotation.from_euler("y", tilt_deg, degrees=True).as_matrix()
    scanner = SimulatedOct(Scene((plane(), make_T(R, [xc, 0.0, z0]))), preset=FINE)
    volume = scanner.acquire()
    z_true = z0 - math.tan(math.radians(tilt_deg)) * (X - xc)
    hits = scanner.last_hits
    assert hits is not None
    np.testing.assert_allclose(hits.depth_mm, z_true, atol=1e-5)
    np.testing.assert_allclose(hits.cos_incidence, math.cos(math.radians(tilt_deg)), atol=1e-5)
    dz = FINE.voxel_size_um[2] / 1000.0
    threshold = surface_threshold(TISSUE, math.cos(math.radians(tilt_deg)), z_true.max(), 3.0)
    k = first_run(volume.data, threshold, run=1)
    assert np.all(k >= 0)
    err = (k + 0.5) * dz - z_true
    assert np.max(np.abs(err)) <= dz
    # A low threshold (15 dB) needs a run against noise; it finds the blurred onset of the
    # return, up to the PSF's reach (~3 voxels) above the surface but never below it.
    onset = first_run(volume.data, byte_of_db(15.0), run=3)
    lead = (z_true / dz).astype(int) - onset
    assert np.all(lead >= 0)
    assert np.all(lead <= 3)
    assert np.mean(lead >= 1) > 0.5
    # The tilt is seen: the depth along x follows the slope (not a quantised constant).
    slope = np.polyfit(X[:, 0], ((k + 0.5) * dz).mean(axis=1), 1)[0]
    assert slope == pytest.approx(-math.tan(math.radians(tilt_deg)), rel=0.05)


def test_speckle_is_fully_developed_before_log_compression() -> None:
    preset = ScanPreset("speckle", (64, 64, 96), (20.0, 20.0, 3.46))
    z0 = 0.05
    scanner = SimulatedOct(Scene((plane(), make_T(t=[0.0, 0.0, z0]))), preset=preset)
    linear = scanner.acquire_linear()
    assert linear.dtype == np.float32
    assert linear.shape == preset.shape
    k = int(z0 / 0.00346) + 20  # 70 µm into the bulk: ~23 dB over the floor
    sample = linear[..., k].ravel()
    normalised = sample / sample.mean()
    # Exponential intensity: contrast std/mean = 1 and a KS test against Exp(1).
    assert normalised.std() == pytest.approx(1.0, abs=0.06)
    assert stats.kstest(normalised, "expon").pvalue > 0.01
    # In dB it is not Gaussian-symmetric: the long lower tail of log(Exp(1)).
    assert stats.skew(10 * np.log10(normalised)) < -0.8
    # Correlated along depth over about the PSF (5.5 µm ≈ 1.6 voxels), not between A-scans.
    a, b = linear[..., k].ravel(), linear[..., k + 1].ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.3
    lateral = np.corrcoef(linear[:-1, :, k].ravel(), linear[1:, :, k].ravel())[0, 1]
    assert abs(lateral) < 0.08
    # Background noise: its own exponential intensity, mean = the noise floor (1).
    noise = linear[..., :5].ravel()  # above the surface (z0 = 14 voxels down)
    assert noise.mean() == pytest.approx(1.0, rel=0.05)
    assert stats.kstest(noise, "expon").pvalue > 0.01


def test_linear_and_compressed_agree_and_ascans_can_be_selected() -> None:
    scene = Scene((plane(), make_T(t=[0.0, 0.0, 0.3])))
    volume = SimulatedOct(scene, preset=FINE, seed=5).acquire()
    full = SimulatedOct(scene, preset=FINE, seed=5)
    np.testing.assert_array_equal(full.compress(full.acquire_linear()), volume.data)
    ij = np.array([[0, 0], [7, 3], [29, 24]])
    rows = SimulatedOct(scene, preset=FINE, seed=5).acquire_linear(ij)
    assert rows.shape == (3, FINE.shape[2])
    np.testing.assert_array_equal(full.compress(rows), volume.data[ij[:, 0], ij[:, 1]])


STEEP = ScanPreset("steep", (60, 6, 256), (10.0, 80.0, 13.84))


def scan_mesa(wall_deg: float, material: Material = TISSUE):
    """Peak byte per A-scan and the hits of a truncated pyramid (flat top up, walls
    ``wall_deg`` from the horizontal) under the STEEP grid."""
    height, (ax, ay), z_top = 1.5, (0.12, 5.0), 0.8
    run = height / math.tan(math.radians(wall_deg))
    pts = [[sx * ax, sy * ay, z_top] for sx in (-1, 1) for sy in (-1, 1)]
    pts += [[sx * (ax + run), sy * (ay + run), z_top + height] for sx in (-1, 1) for sy in (-1, 1)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(pts)))
    hull, _ = cloud.compute_convex_hull()
    T = make_T(t=[STEEP.fov_mm[0] / 2, STEEP.fov_mm[1] / 2, 0.0])
    scanner = SimulatedOct(Scene((SimBody("mesa", hull, material), T)), preset=STEEP)
    peak = scanner.acquire().data.max(axis=-1)
    hits = scanner.last_hits
    assert hits is not None
    wall = np.isfinite(hits.depth_mm) & (
        np.abs(hits.cos_incidence - math.cos(math.radians(wall_deg))) < 1e-3
    )
    top = np.isfinite(hits.depth_mm) & (hits.cos_incidence > 0.999)
    assert wall.sum() >= 12
    assert top.sum() >= 12
    return peak, wall, top


def test_steep_faces_return_nothing_flat_ones_do() -> None:
    peak, wall, top = scan_mesa(85.0)
    assert np.all(peak[wall] < byte_of_db(NOISE_MAX_DB))  # background only
    assert np.all(peak[top] > byte_of_db(25.0))
    # A moderate slope (60°: cos² = 0.25, -6 dB) still returns.
    peak, wall, _ = scan_mesa(60.0)
    assert np.all(peak[wall] > byte_of_db(20.0))


def test_the_incidence_cut_off_alone_silences_steep_faces() -> None:
    # No cos^m law: only the cut-off angle decides.
    flat_law = Material("flat-law", 35.0, 3.0, 25.0, incidence_exponent=0.0, max_incidence_deg=80.0)
    peak, wall, _ = scan_mesa(85.0, flat_law)
    assert np.all(peak[wall] < byte_of_db(NOISE_MAX_DB))
    wider = dataclasses.replace(flat_law, max_incidence_deg=89.0)
    peak, wall, _ = scan_mesa(85.0, wider)
    assert np.all(peak[wall] > byte_of_db(20.0))


def test_field_of_view_clipping() -> None:
    preset = QUARTER
    _, fy, fz = preset.fov_mm
    dz = preset.voxel_size_um[2] / 1000.0
    X, _ = centres_mm(preset)
    # A 35° tilted plane whose depth runs from above z = 0 to below the depth range, and that
    # ends laterally at x = 7 mm (it extends beyond the grid elsewhere).
    tilt = math.radians(35.0)
    body = plane(x_mm=(-2.0 / math.cos(tilt), 7.0 / math.cos(tilt)))  # oct x in [-2, 7]
    R = Rotation.from_euler("y", -35.0, degrees=True).as_matrix()  # z grows with x
    z_at_0 = -0.6
    scanner = SimulatedOct(Scene((body, make_T(R, [0.0, fy / 2, z_at_0]))), preset=preset)
    volume = scanner.acquire()
    hits = scanner.last_hits
    assert hits is not None
    z_true = z_at_0 + math.tan(tilt) * X
    beyond = X > 7.0 + 0.05
    assert np.all(np.isnan(hits.depth_mm[beyond]))
    np.testing.assert_allclose(hits.depth_mm[X < 6.95], z_true[X < 6.95], atol=1e-4)
    threshold = surface_threshold(TISSUE, math.cos(tilt), fz, 10.0)
    k = first_run(volume.data, threshold, run=1)
    peak = volume.data.max(axis=-1)
    inside = (z_true > 2 * dz) & (z_true < fz - 2 * dz) & ~beyond
    below = (z_true > fz + 0.02) & ~beyond
    above = z_true < -0.05
    assert inside.sum() > 500
    assert below.sum() > 100
    assert above.sum() > 100
    assert np.max(np.abs((k[inside] + 0.5) * dz - z_true[inside])) <= dz
    # Below the range or off the body: background only.
    assert np.all(peak[below] < byte_of_db(NOISE_MAX_DB))
    assert np.all(peak[beyond] < byte_of_db(NOISE_MAX_DB))
    # Above z = 0: the surface itself is lost; only the bulk beneath it enters at the top.
    top = volume.data[..., 0]
    surface_db = TISSUE.surface_reflectance_db + 20.0 * math.log10(math.cos(tilt))
    entering = above & (z_true > -0.1)
    assert entering.sum() > 100
    assert byte_of_db(NOISE_MAX_DB) < np.median(top[entering]) < byte_of_db(surface_db - 6.0)


def test_a_surface_above_the_volume_shadows_what_lies_behind() -> None:
    metal = MATERIALS["platform"]
    preset = ScanPreset("shadow", (40, 20, 128), (40.0, 40.0, 13.84))
    cover = plane(metal, x_mm=(-1.0, 0.8))
    scene = Scene((plane(metal), make_T(t=[0.0, 0.0, 1.0])), (cover, make_T(t=[0, 0, -0.2])))
    scanner = SimulatedOct(scene, preset=preset)
    peak = scanner.acquire().data.max(axis=-1)
    X, _ = centres_mm(preset)
    hits = scanner.last_hits
    assert hits is not None
    shadowed = X < 0.78
    assert np.all(hits.body_index[shadowed] == 1)
    assert np.all(hits.body_index[X > 0.82] == 0)
    assert np.all(peak[shadowed] < byte_of_db(NOISE_MAX_DB))
    assert np.all(peak[X > 0.82] > byte_of_db(35.0))


def test_reproducible_with_a_seed_fresh_noise_every_acquisition() -> None:
    scene = Scene((plane(), make_T(t=[0.0, 0.0, 0.2])))
    a, b = SimulatedOct(scene, preset=FINE, seed=11), SimulatedOct(scene, preset=FINE, seed=11)
    a1, b1 = a.acquire(), b.acquire()
    np.testing.assert_array_equal(a1.data, b1.data)
    a2, b2 = a.acquire(), b.acquire()
    np.testing.assert_array_equal(a2.data, b2.data)
    assert np.mean(a1.data != a2.data) > 0.5  # new noise and speckle
    assert (a1.metadata["acquisition"], a2.metadata["acquisition"]) == (0, 1)
    other = SimulatedOct(scene, preset=FINE, seed=12).acquire()
    assert np.mean(other.data != a1.data) > 0.5
    n1, n2 = (
        SimulatedOct(scene, preset=FINE, seed=None),
        SimulatedOct(scene, preset=FINE, seed=None),
    )
    assert np.mean(n1.acquire().data != n2.acquire().data) > 0.5


def test_volumes_handed_out_are_never_overwritten() -> None:
    scanner = SimulatedOct(Scene((plane(), make_T(t=[0.0, 0.0, 0.2]))), preset=FINE)
    kept = [scanner.acquire() for _ in range(4)]
    copies = [v.data.copy() for v in kept]
    for _ in range(3):
        scanner.acquire()  # reuses only buffers nobody holds
    for v, c in zip(kept, copies, strict=True):
        np.testing.assert_array_equal(v.data, c)


def test_platform_mesh_is_deterministic_with_clutter() -> None:
    a, b, c = make_platform_body(seed=0), make_platform_body(seed=0), make_platform_body(seed=1)
    np.testing.assert_array_equal(np.asarray(a.mesh.vertices), np.asarray(b.mesh.vertices))
    assert len(a.mesh.vertices) != len(c.mesh.vertices) or not np.array_equal(
        np.asarray(a.mesh.vertices), np.asarray(c.mesh.vertices)
    )
    region = a.triangle_region
    assert region is not None
    assert len(region) == len(a.mesh.triangles)
    assert {REGION_PLATE, REGION_DUST, REGION_TAPE} <= set(np.unique(region))
    assert a.material_of(REGION_DUST).name == "dust"
    assert a.material_of(REGION_TAPE).name == "tape"
    v = np.asarray(a.mesh.vertices)
    tri = np.asarray(a.mesh.triangles)
    normals = np.asarray(a.mesh.triangle_normals)
    top = (region == REGION_PLATE) & np.all(np.abs(v[tri][..., 2]) < 1e-9, axis=1)
    assert top.sum() > 1000
    assert np.all(normals[top, 2] > 0.999)
    dust = v[np.unique(tri[region == REGION_DUST])]
    assert dust[:, 2].min() > -0.02
    assert dust[:, 2].max() < 0.1


def test_platform_holes_return_nothing_in_the_depth_range() -> None:
    preset = PRESETS["half"]
    fx, fy, _ = preset.fov_mm
    T = make_T(np.diag([1.0, -1.0, -1.0]), [fx / 2, fy / 2, 1.5])  # top up to the scanner
    scanner = SimulatedOct(Scene((make_platform_body(seed=0), T)), preset=preset)
    volume = scanner.acquire()
    hits = scanner.last_hits
    assert hits is not None
    X, Y = centres_mm(preset)
    spec = PlatformSpec()
    # Hole centres in the oct frame (platform y and z are flipped).
    centres = hole_centres_mm(spec) * [1.0, -1.0] + [fx / 2, fy / 2]
    dist = np.min(np.hypot(X[..., None] - centres[:, 0], Y[..., None] - centres[:, 1]), axis=-1)
    names = [m.name for m in hits.materials]
    taped = hits.material_index == names.index("tape")  # tape may cover a hole
    in_hole = (dist < spec.hole_diameter_mm / 2 - 0.05) & ~taped
    assert in_hole.sum() > 1000  # several holes are in view
    assert np.all(np.isnan(hits.depth_mm[in_hole]))
    assert np.all(volume.data[in_hole].max(axis=-1) < byte_of_db(NOISE_MAX_DB))
    # Elsewhere the plate (or the tape, 60 µm proud, or dust) is there and returns.
    solid = dist > spec.hole_diameter_mm / 2 + 0.05
    assert np.all(hits.depth_mm[solid] <= 1.5 + 1e-4)
    assert np.all(hits.depth_mm[solid] > 1.5 - 0.1)
    k = first_run(volume.data, byte_of_db(25.0))
    assert np.mean(k[solid] >= 0) > 0.99
    dust = hits.material_index == names.index("dust")
    assert dust.sum() >= 3
    assert np.all(hits.depth_mm[dust] < 1.5 - 0.003)


def test_closed_scanner_refuses() -> None:
    from server.devices.interfaces import DeviceError

    scanner = SimulatedOct(Scene(), preset=FINE)
    scanner.close()
    assert not scanner.connected
    with pytest.raises(DeviceError):
        scanner.acquire()
