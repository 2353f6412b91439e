"""The simulator's artefacts at ``rig`` (issue 21), each measured on a simulated volume and
each against its own control without it (so that each test fails without its effect):
fixed lines (level and depth), the default DC residue, a cover's faces at their depths,
saturating near normal incidence, the refraction's shift of what lies below (coverslip
and liquid), the mirror's fold-back, moist surfaces' glints, the harmonic ghost; the
schema's refusals and ``ideal``'s refusal of artefacts."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest
from pydantic import ValidationError

from server.devices.presets import ScanPreset
from server.devices.sim import artefact_covers
from server.devices.sim.artefacts import N_GLASS, N_WATER, parse_artefacts
from server.devices.sim.oct import MATERIALS, Material, SimBody, SimulatedOct
from server.devices.sim.realism import RigRealism
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import make_T

#: Still (no vibration, no drift), without the default residue unless a test wants it.
QUIET = RigRealism(vibration_um=0.0, drift_um_per_min=0.0, dc_db=0.0, fpn_lines=0)
GRID = ScanPreset("grid", (40, 40, 512), (20.0, 20.0, 3.46))
DZ_MM = GRID.voxel_size_um[2] / 1000.0
#: The platform's top with no platform in the scene (artefact_covers' home, oct depth).
PLATFORM_MM = 3.0
F64 = npt.NDArray[np.float64]


class Scene:
    def __init__(self, *bodies: tuple[SimBody, F64]) -> None:
        self.bodies = list(bodies)

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, F64]]:
        return self.bodies


def plane(material: Material = MATERIALS["tissue"]) -> SimBody:
    v = [[-30.0, -30.0, 0.0], [30.0, -30.0, 0.0], [30.0, 30.0, 0.0], [-30.0, 30.0, 0.0]]
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    )
    return SimBody(f"plane-{material.name}", mesh, material)


def tilted(z_mm: float, tilt_deg: float) -> F64:
    c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    return make_T(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]), [0.4, 0.4, z_mm])


def linear(
    artefacts: dict,
    *,
    z_mm: float = 1.2,
    tilt_deg: float = 8.0,
    seed: int = 1,
    realism: RigRealism = QUIET,
) -> tuple[npt.NDArray[np.float32], SimulatedOct]:
    """One linear volume of a tissue plane with ``artefacts``, and its scanner."""
    scanner = SimulatedOct(
        Scene((plane(), tilted(z_mm, tilt_deg))),
        preset=GRID,
        seed=seed,
        realism="rig",
        rig_realism=realism,
    )
    scanner.set_artefacts(parse_artefacts(artefacts))
    return scanner.acquire_linear(), scanner


def db(x: float) -> float:
    return 10.0 * math.log10(x)


def centroid_mm(volume: npt.NDArray[np.float32], lo_mm: float, hi_mm: float) -> F64:
    """(nx, ny) depth of each A-scan's brightest return within [lo, hi): the intensity
    centroid (over the floor) of the 5 voxels about its peak."""
    a, b = int(lo_mm / DZ_MM), int(hi_mm / DZ_MM)
    k = a + np.argmax(volume[..., a:b], axis=2)
    ks = np.clip(k[..., None] + np.arange(-2, 3), 0, volume.shape[2] - 1)
    w = np.maximum(np.take_along_axis(volume, ks, 2) - 1.0, 0.0)
    return ((w * (ks + 0.5)).sum(2) / w.sum(2)) * DZ_MM


def face_depth(x_mm: F64, *, height_mm: float, tilt_deg: float) -> F64:
    """Depth under x of a plane ``height_mm`` above the home platform, tilted about its y
    (the platform's frame: z up, x along oct x; oct depth = 3 mm - height)."""
    t = math.radians(tilt_deg)
    return PLATFORM_MM - (height_mm - math.sin(t) * x_mm) / math.cos(t)


def grid_x_mm() -> F64:
    return (np.arange(GRID.shape[0]) + 0.5) * GRID.voxel_size_um[0] / 1000.0


# --- fixed lines and the default residue ---------------------------------------------------


@pytest.mark.parametrize(("depth_mm", "level_db"), [(0.2, 12.0), (0.7, 6.0)])
def test_a_fixed_line_is_at_its_depth_and_level_over_the_floor(
    depth_mm: float, level_db: float
) -> None:
    lines = {"fixed_lines": [{"depth_mm": depth_mm, "db": level_db}]}
    for given in (lines, {}):
        volume, _ = linear(given, z_mm=1.5)
        profile = volume[..., :400].reshape(-1, 400).mean(axis=0)  # above the plane
        floor = float(np.median(profile))
        k = int(depth_mm / DZ_MM)
        peak = k - 3 + int(np.argmax(profile[k - 3 : k + 4]))
        if given:
            assert db(profile[peak] / floor) == pytest.approx(level_db, abs=1.5)
            assert abs((peak + 0.5) * DZ_MM - depth_mm) <= DZ_MM
        else:  # no line, no peak
            assert db(profile[peak] / floor) < 1.0


def test_the_default_dc_residue_lies_at_zero_delay() -> None:
    volume, _ = linear({}, z_mm=1.5, realism=dataclasses.replace(QUIET, dc_db=6.0))
    quiet, _ = linear({}, z_mm=1.5)
    for v, first in ((volume, (4.5, 6.5)), (quiet, (-0.5, 0.5))):
        profile = v[..., :400].reshape(-1, 400).mean(axis=0)
        floor = float(np.median(profile))
        assert first[0] < db(profile[0] / floor) < first[1]  # the first 3.5 µm
        assert abs(db(profile[int(0.15 / DZ_MM)] / floor)) < 0.5  # gone by 150 µm


# --- covers ---------------------------------------------------------------------------------


def test_a_coverslip_shows_both_faces_and_shifts_what_lies_below() -> None:
    tilt, height = 2.0, 2.6  # top face ~0.4 mm down; 2°: not saturating
    cover = {"cover": {"kind": "coverslip", "z_mm": height, "tilt_deg": tilt}}
    with_cover, _ = linear(cover, tilt_deg=5.0)  # the tissue: not saturating either
    without, _ = linear({}, tilt_deg=5.0)
    x = grid_x_mm()[:, None]
    top = face_depth(x, height_mm=height, tilt_deg=tilt)
    bottom_geo = face_depth(x, height_mm=height - 0.15, tilt_deg=tilt)
    bottom = top + N_GLASS * (bottom_geo - top)
    got_top = centroid_mm(with_cover, 0.3, 0.5)
    got_bottom = centroid_mm(with_cover, 0.55, 0.75)
    assert np.abs(got_top - top).max() < DZ_MM
    assert np.abs(got_bottom - bottom).max() < DZ_MM
    assert db(float(with_cover[..., int(0.4 / DZ_MM)].mean())) > 30.0
    assert db(float(without[..., int(0.4 / DZ_MM)].mean())) < 3.0
    # The tissue below: (n - 1)·thickness along the ray deeper, its truth unchanged.
    shift_um = (got := centroid_mm(with_cover, 1.1, 1.4) - centroid_mm(without, 1.1, 1.4)) * 1e3
    expected_um = (N_GLASS - 1.0) * (bottom_geo - top) * 1e3
    assert float(np.mean(shift_um - expected_um)) == pytest.approx(0.0, abs=3.0), got.mean()
    assert float(np.mean(expected_um)) == pytest.approx(78.0, abs=1.0)


def test_a_liquid_shifts_an_immersed_surface_by_n_minus_1_times_its_depth() -> None:
    tilt, height = 2.0, 2.5  # surface ~0.5 mm down, the tissue 0.7 mm under it
    with_liquid, _ = linear({"cover": {"kind": "liquid", "z_mm": height, "tilt_deg": tilt}})
    without, _ = linear({})
    surface = face_depth(grid_x_mm()[:, None], height_mm=height, tilt_deg=tilt)
    assert np.abs(centroid_mm(with_liquid, 0.4, 0.6) - surface).max() < DZ_MM
    tissue = centroid_mm(without, 1.0, 1.6)
    shift = centroid_mm(with_liquid, 1.0, 1.7) - tissue
    expected = (N_WATER - 1.0) * (tissue - surface)  # ~0.23 mm: 33 µm per 0.1 mm
    assert float(np.mean(shift - expected)) * 1e3 == pytest.approx(0.0, abs=3.0)


def test_a_cover_facing_the_beam_saturates_and_a_tilted_one_does_not() -> None:
    def streaked(tilt_deg: float) -> float:
        cover = {"cover": {"kind": "coverslip", "z_mm": 2.6, "tilt_deg": tilt_deg}}
        volume, _ = linear(cover, realism=dataclasses.replace(QUIET, session_db=0.0))
        # A streak lifts the whole A-scan: its median over the depths above the tissue.
        return float(np.mean(np.median(volume[..., 260:340], axis=2) > 10.0))

    assert streaked(0.0) == 1.0
    assert streaked(3.0) == 0.0


def test_a_face_above_zero_delay_clips_the_camera_and_shows_only_in_the_mirror() -> None:
    """The camera clips the fringes whichever side of zero delay the face lies; its image
    at |z| is there only with the mirror."""
    cover = {"kind": "coverslip", "z_mm": 3.4, "tilt_deg": 0.0}  # both faces above z = 0
    realism = dataclasses.replace(QUIET, session_db=0.0)
    k = int(0.4 / DZ_MM)  # the top face folded
    for mirror in (True, False):
        volume, _ = linear({"cover": cover, "mirror": mirror}, realism=realism)
        assert np.all(np.median(volume[..., 260:340], axis=2) > 10.0)  # streaked
        face = float(np.median(volume[..., k - 2 : k + 3].max(axis=2)))
        assert (db(face) > 40.0) == mirror


def test_the_mirror_folds_what_lies_above_zero_delay_back() -> None:
    z_mm = -0.3  # the plane above the volume's top
    for mirror in (True, False):
        volume, scanner = linear({"mirror": mirror}, z_mm=z_mm, tilt_deg=8.0)
        hits = scanner.last_hits
        assert hits is not None and np.all(hits.depth_mm < 0.0)
        folded = -hits.depth_mm  # where each A-scan's surface folds back to
        k = np.floor(folded / DZ_MM).astype(int)
        ks = np.clip(k[..., None] + np.arange(-12, 13), 0, GRID.shape[2] - 1)
        window = np.take_along_axis(volume, ks, 2)
        peak_mm = np.take_along_axis(ks, np.argmax(window, 2)[..., None], 2)[..., 0] + 0.5
        if mirror:
            assert np.median(np.abs(peak_mm * DZ_MM - folded)) <= DZ_MM
            assert db(float(np.median(window.max(axis=2)))) > 25.0
        else:
            assert db(float(np.median(window.max(axis=2)))) < 15.0


# --- bright returns -------------------------------------------------------------------------


def test_moist_glints_brighten_faces_near_normal_incidence_and_roll_off() -> None:
    def surface_db(tilt_deg: float, realism: RigRealism) -> float:
        volume, scanner = linear({}, z_mm=1.0, tilt_deg=tilt_deg, realism=realism)
        hits = scanner.last_hits
        assert hits is not None
        k = np.floor(hits.depth_mm / DZ_MM).astype(int)
        ks = np.clip(k[..., None] + np.arange(-1, 2), 0, GRID.shape[2] - 1)
        return db(float(np.mean(np.take_along_axis(volume, ks, 2).max(axis=2))))

    matte = dataclasses.replace(QUIET, glint_reflectance=0.0)
    glint_gain = surface_db(4.5, QUIET) - surface_db(12.0, QUIET)
    matte_gain = surface_db(4.5, matte) - surface_db(12.0, matte)
    assert matte_gain < 1.0  # cos² alone: 0.2 dB
    assert glint_gain > 8.0  # the glint: 49 dB at 4.5°, 32 dB at 12° (over 35 diffuse)


def test_a_saturated_return_has_its_ghost_at_twice_its_depth() -> None:
    z_mm = 0.6

    def bump_db(tilt_deg: float) -> float:
        volume, _ = linear({}, z_mm=z_mm, tilt_deg=tilt_deg)
        profile = volume.reshape(-1, GRID.shape[2]).mean(axis=0)
        k = int(2 * z_mm / DZ_MM)
        base = np.median(np.r_[profile[k - 40 : k - 20], profile[k + 20 : k + 40]])
        return db(float(profile[k - 3 : k + 4].max() / base))

    assert bump_db(0.0) > 6.0  # saturated (facing the beam): its ghost
    assert bump_db(6.0) < 2.0  # not saturated: none


# --- refusals -------------------------------------------------------------------------------


def test_artefacts_are_refused_at_ideal_and_a_wrong_key_in_words() -> None:
    rig = SimulatedRig(preset="quarter", realism="ideal")
    with pytest.raises(ValueError, match="realism 'rig'"):
        rig.set_artefacts({"mirror": True})
    rig.set_artefacts({})  # none is fine
    with pytest.raises(ValidationError, match="unknown key 'vibration' in the motion; the keys"):
        parse_artefacts({"motion": {"vibration": 1.0}})
    with pytest.raises(ValidationError, match="greater than or equal to 0"):
        parse_artefacts({"motion": {"settle_um": -1.0}})
    with pytest.raises(ValidationError, match="less than or equal to 15"):
        parse_artefacts({"cover": {"kind": "coverslip", "z_mm": 1.0, "tilt_deg": 16.0}})
    motion = parse_artefacts({"motion": {"vibration_um": 1.0, "vibration_hz": 10.0}}).motion
    rig = SimulatedRig(preset="quarter", realism="rig")
    rig.set_artefacts({"motion": {"vibration_um": 1.0, "vibration_hz": 10.0}})
    assert rig.artefacts.motion == motion  # passed through to the scanner
    # A real scanner does not say there is a coverslip: the volume does not either.
    assert "artefacts" not in rig.scanner.acquire().metadata


def test_the_numba_loops_match_their_numpy_oracles(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.devices.sim import artefact_lines as lines
    from server.devices.sim.oct_model import OctPhysics

    physics = OctPhysics(noise_floor_db=2.0)
    rng = np.random.default_rng(3)
    rows0 = rng.integers(0, 256, size=(300, 128), dtype=np.uint8)
    profile = lines.line_profile([(0.1, 12.0), (0.3, 4.0)], nz=128, dz_mm=DZ_MM, sigma_mm=0.003)
    bins = lines.phase_table(rng)
    phase_at = rng.integers(0, len(bins) - 600, size=300)
    cos = lines.cos_table(rng)
    z = rng.uniform(-0.01, 0.45, size=300)
    level = 10.0 ** rng.uniform(0.0, 7.0, size=300)
    out = {}
    for name, patch in (("numba", False), ("numpy", True)):
        if patch:
            monkeypatch.setattr(lines, "_kernel", None)
            monkeypatch.setattr(lines, "_windows_kernel", None)
        rows = rows0.copy()
        lines.apply_lines(rows, profile, phase_bins=bins, phase_at=phase_at, physics=physics)
        lines.add_windows(
            rows,
            row_index=np.arange(300),
            z_mm=z,
            level=level,
            sigma_mm=0.003,
            sigma_psf_mm=0.0025,
            dz_mm=DZ_MM,
            cos_phase=cos,
            phase_at=phase_at,
            physics=physics,
        )
        out[name] = rows.astype(int)
    assert lines._kernel is None  # the numpy run did run without numba
    assert np.abs(out["numba"] - out["numpy"]).max() <= 1  # float32 against float64 rounding
    assert (out["numba"] != rows0).mean() > 0.05


def test_a_coverslip_rests_on_a_sample_taller_than_its_spacers() -> None:
    """Glass does not pass through a sample: a coverslip given a height below a body's top
    lies on the body's highest vertex within the field, tilted as given; one clear of it, a
    dish and a liquid are as given. In a volume its bottom face then lies above the box."""
    box = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 1.0)  # 1 mm tall, within the field
    body = SimBody("box", box, MATERIALS["tissue"])
    T_box = make_T(np.eye(3), [0.2, 0.2, 0.8])  # its top 2.2 mm over the home platform
    T_platform = artefact_covers.default_T_oct_platform()
    x_mm = y_mm = grid_x_mm()
    bodies = [(body, T_box)]
    low = parse_artefacts({"cover": {"kind": "coverslip", "z_mm": 1.5, "tilt_deg": 2.0}}).cover
    assert low is not None
    rested = artefact_covers.resting_cover(
        low, T_oct_platform=T_platform, bodies=bodies, x_mm=x_mm, y_mm=y_mm
    )
    # the box's top corners in the platform frame (its x the oct frame's), along the tilted
    # normal, plus the glass's thickness
    t = math.radians(2.0)
    corners_x = np.array([0.2, 0.6])
    highest = float(np.max(corners_x * math.sin(t) + 2.2 * math.cos(t)))
    assert rested.top_mm == pytest.approx(highest + 0.15, abs=1e-9)
    assert rested.tilt_deg == 2.0
    for clear in (
        {"kind": "coverslip", "z_mm": 2.5, "tilt_deg": 2.0},
        {"kind": "liquid", "z_mm": 1.5, "tilt_deg": 2.0},
        {"kind": "dish"},
    ):
        cover = parse_artefacts({"cover": clear}).cover
        assert cover is not None
        same = artefact_covers.resting_cover(
            cover, T_oct_platform=T_platform, bodies=bodies, x_mm=x_mm, y_mm=y_mm
        )
        assert same is cover
    # rendered: the glass's bottom face (n·t under its top) lies above the box's top
    scanner = SimulatedOct(Scene(*bodies), preset=GRID, seed=1, realism="rig", rig_realism=QUIET)
    scanner.set_artefacts(parse_artefacts({"cover": low.model_dump(exclude_unset=True)}))
    volume = scanner.acquire_linear()
    top = centroid_mm(volume, 0.3, 0.75)  # the first face, ~0.63 mm down
    expected = face_depth(grid_x_mm()[:, None], height_mm=rested.top_mm, tilt_deg=2.0)
    assert np.abs(top - expected).max() < DZ_MM
