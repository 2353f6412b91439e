"""Motion within a C-scan at ``rig`` realism (``server.devices.sim.motion``): each A-scan at
its own time on the rig clock, the scene shifted by the table's vibration, the hexapod's
ringing after its last move and the creep. Each is measured on simulated volumes: the
surface depth of a flat sample along the slow axis (one B-scan after another)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest
from scipy import optimize

from server.devices.clock import SimulatedClock
from server.devices.presets import ScanPreset
from server.devices.sim.motion import MoveEnd, ScanMotion
from server.devices.sim.oct import MATERIALS, ScanTiming, SimBody, SimulatedOct
from server.devices.sim.realism import RigRealism
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import make_T

#: 100 A-scans per B-scan, 256 B-scans, 128 voxels of the paper's axial pitch.
GRID = ScanPreset("slow", (100, 256, 128), (20.0, 20.0, 3.46))
#: A slower line rate, so that 100 x 256 A-scans take as long as a full C-scan's B-scans
#: (8 ms each, 2.05 s in all): the motion's time scale with a seventh of the A-scans.
TIMING = ScanTiming(line_rate_hz=12500.0, flyback_s=0.0)
STILL = ScanMotion(vibration_um=0.0, settle_um=0.0, creep_um_per_min=0.0)


class Scene:
    """A flat anodised plate 0.2 mm down, tilted 5° about y (matte: no saturation; its bulk
    dies within a few µm), and a hexapod's last move when one is given (``MotionSource``)."""

    def __init__(self, move: MoveEnd | None = None) -> None:
        v = [[-30.0, -30.0, 0.0], [30.0, -30.0, 0.0], [30.0, 30.0, 0.0], [-30.0, 30.0, 0.0]]
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
        )
        self.body = SimBody("plane", mesh, MATERIALS["platform"])
        c, s = math.cos(math.radians(5.0)), math.sin(math.radians(5.0))
        self.T = make_T(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]), [0.4, 2.5, 0.2])
        self.move = move

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, npt.NDArray[np.float64]]]:
        return [(self.body, self.T)]

    def last_move_oct(self) -> MoveEnd | None:
        return self.move


def scanner(motion: ScanMotion, *, scene: Scene | None = None, seed: int = 3) -> SimulatedOct:
    oct_ = SimulatedOct(
        scene or Scene(),
        preset=GRID,
        seed=seed,
        timing=TIMING,
        clock=SimulatedClock(),
        realism="rig",
    )
    oct_.set_motion(motion)
    return oct_


def depths_um(oct_: SimulatedOct) -> npt.NDArray[np.float64]:
    """(nx, ny) each A-scan's surface depth, µm, measured on a linear volume: its brightest
    voxel refined by a parabola through the log of it and its two neighbours (exact for a
    Gaussian PSF)."""
    linear = oct_.acquire_linear().astype(np.float64)
    nz = linear.shape[2]
    k = np.clip(np.argmax(linear, axis=2), 1, nz - 2)
    a, b, c = (
        np.log(np.take_along_axis(linear, (k + d)[..., None], 2)[..., 0]) for d in (-1, 0, 1)
    )
    return (k + 0.5 + 0.5 * (a - c) / (a - 2.0 * b + c)) * GRID.voxel_size_um[2]


def motion_series(
    motion: ScanMotion, *, move_after_s: float | None = None, seed: int = 3
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The axial motion a C-scan shows, A-scan by A-scan in scan order: (time from the scan's
    start, s; depth less that of a still scan of the same scanner, µm). ``move_after_s``: an
    axial 50 µm move ends that long before the scan starts. An A-scan whose surface speckle
    is too dark to find reads noise: such outliers (over 10 µm off) are interpolated."""
    scene = Scene()
    oct_ = scanner(STILL, scene=scene, seed=seed)
    still = depths_um(oct_)
    start_s = oct_.clock.now_s()
    if move_after_s is not None:
        scene.move = MoveEnd(start_s - move_after_s, np.array([0.0, 0.0, 0.05]))
    oct_.set_motion(motion)
    dz = (depths_um(oct_) - still).T.ravel()  # (j, i): B-scan after B-scan, x fast
    t = np.arange(len(dz)) / TIMING.line_rate_hz + 0.5 / TIMING.line_rate_hz
    bad = np.abs(dz - np.median(dz)) > 10.0
    dz[bad] = np.interp(t[bad], t[~bad], dz[~bad])
    return t, dz


def _line(z: npt.NDArray[np.float64], t: npt.NDArray[np.float64]) -> tuple[float, float]:
    """(peak frequency of the detrended series, its rms)."""
    z = z - np.polyval(np.polyfit(t, z, 1), t)
    spectrum = np.abs(np.fft.rfft(z * np.hanning(len(z))))
    freqs = np.fft.rfftfreq(len(z), t[1] - t[0])
    return float(freqs[1:][np.argmax(spectrum[1:])]), float(np.sqrt(np.mean(z**2)))


@pytest.mark.parametrize("on", [True, False])
def test_the_vibration_shows_at_its_frequency_and_rms_along_the_scan(on: bool) -> None:
    """1 µm rms axial at 10 Hz: the surface depth along the scan has its FFT peak within a
    bin (0.5 Hz) of 10 Hz and an rms (less its linear trend) within 20 % of 1 µm; with the
    vibration off neither holds (the test's own check that it can fail)."""
    t, dz = motion_series(ScanMotion(vibration_um=1.0 if on else 0.0, settle_um=0.0))
    peak_hz, rms = _line(dz, t)
    matched = abs(peak_hz - 10.0) <= 1.0 / t[-1] and abs(rms - 1.0) <= 0.2
    assert matched == on, (peak_hz, rms)


def test_the_default_rig_vibration_is_in_its_volumes() -> None:
    """The default ``rig`` motion (0.3 µm rms axial at 10 Hz, no move) is in the C-scans'
    surface (rms within 20 %, at 10 Hz) and in their metadata."""
    motion = dataclasses.replace(RigRealism().motion, creep_um_per_min=0.0)
    t, dz = motion_series(motion)
    peak_hz, rms = _line(dz, t)
    assert abs(peak_hz - 10.0) <= 1.0 / t[-1] and rms == pytest.approx(0.3, rel=0.2)
    meta = scanner(RigRealism().motion).acquire().metadata
    assert meta["motion"]["vibration_um"] == 0.3 and meta["motion"]["vibration_hz"] == 10.0
    assert meta["motion_rms_um"][2] == pytest.approx(0.3, rel=0.05)


def _ring(t: npt.NDArray[np.float64], a: float, tau: float, f: float, c: float) -> npt.NDArray:
    return a * np.exp(-t / tau) * np.cos(2.0 * math.pi * f * t) + c


@pytest.mark.parametrize("on", [True, False])
def test_the_hexapod_rings_after_a_move_as_specified(on: bool) -> None:
    """An axial move whose travel ended as the C-scan starts: the surface depth rings as
    4 µm·exp(-t/72 ms)·cos(2π·20 Hz·t) (amplitude, decay and frequency each within 10 %)."""
    motion = dataclasses.replace(STILL, settle_um=4.0 if on else 0.0)
    t, dz = motion_series(motion, move_after_s=0.0)
    try:
        (a, tau, f, _), _ = optimize.curve_fit(_ring, t, dz, p0=(4.0, 0.07, 20.0, 0.0))
    except RuntimeError:  # no ring to fit
        a, tau, f = 0.0, 0.0, 0.0
    matched = (
        a == pytest.approx(4.0, rel=0.1)
        and tau == pytest.approx(0.072, rel=0.1)
        and f == pytest.approx(20.0, rel=0.1)
    )
    assert matched == on, (a, tau, f)


def test_the_ring_starts_at_the_end_of_the_rigs_last_move_along_it() -> None:
    """A rig's hexapod move: the scanner's ``MoveEnd`` is the end of its travel on the rig
    clock (before the settling wait) and the sample's displacement in the oct frame; a
    C-scan just after the wait shows the ring's rest (4 µm decayed over 0.15 s: ~0.5 µm)."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=0, realism="rig")
    rig.scanner.set_motion(STILL.with_overrides({"settle_um": 4.0}))
    start_s = rig.clock.now_s()
    rig.hexapod.move_relative(translation_mm=[0.2, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    move = rig.last_move_oct()
    assert move is not None
    assert move.end_s == pytest.approx(start_s + 0.2 / 10.0)
    # The controller's wait: the 4 µm ring decayed to the ±0.5 µm window (72 ms·ln 8).
    assert rig.clock.now_s() == pytest.approx(move.end_s + 0.072 * math.log(8.0))
    # Base x is oct x (the scanner looks down: 180° about x), up to the mounting error.
    assert move.displacement_oct_mm == pytest.approx([0.2, 0.0, 0.0], abs=0.01)
    meta = rig.scanner.acquire().metadata
    rms_x = meta["motion_rms_um"][0]
    # The ring's rms over a 0.15 s quarter scan starting at 0.5 µm and decaying: 0.1-0.4 µm.
    assert 0.1 < rms_x < 0.4, rms_x
    assert meta["motion_rms_um"][1] < 0.05 and meta["motion_rms_um"][2] < 0.05


@pytest.mark.parametrize("length_um", [0.3, 1.0, 2.0, 3.0, 200.0])
def test_the_settling_wait_is_the_time_the_ring_takes_into_the_on_target_window(
    length_um: float,
) -> None:
    """At ``rig`` the controller waits until the ring (at most the move's length at the
    sample) is within ±0.5 µm, no longer than the fixed 0.15 s (issue 27): a move of a few µm
    settles in tens of ms, one under the window at once; a C-scan after any of them sees
    the ring's rest within the window. At ``ideal`` (no ring) the wait stays 0.15 s."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=0, realism="rig")
    rig.scanner.set_motion(STILL.with_overrides({"settle_um": 4.0}))
    before = rig.clock.ledger()
    rig.hexapod.move_relative(translation_mm=[length_um / 1000.0, 0, 0], rotation_deg=[0, 0, 0])
    move = rig.last_move_oct()
    assert move is not None
    ring_um = min(4.0, 1000.0 * float(np.linalg.norm(move.displacement_oct_mm)))
    wait_s = rig.clock.ledger().since(before).seconds["settle"]
    expected_s = min(0.15, 0.072 * math.log(ring_um / 0.5)) if ring_um > 0.5 else 0.0
    assert wait_s == pytest.approx(expected_s, abs=1e-9)
    assert wait_s < 0.15 if length_um < 3.5 else wait_s == pytest.approx(0.072 * math.log(8))
    left_um = ring_um * math.exp(-wait_s / 0.072)  # the envelope as the next scan starts
    assert left_um <= 0.5 + 1e-9
    ideal = SimulatedRig(preset="quarter", sample="fly", seed=0)
    ideal.hexapod.move_relative(translation_mm=[length_um / 1000.0, 0, 0], rotation_deg=[0, 0, 0])
    assert ideal.clock.ledger().seconds["settle"] == pytest.approx(0.15)


@pytest.mark.parametrize("on", [True, False])
def test_the_creep_shows_as_a_slope_along_the_scan(on: bool) -> None:
    """120 µm/min (2 µm/s) of creep: the surface depth rises along the scan at the creep's
    axial speed (that of the true pose's drift, ``drift_mm``) within 10 %."""
    creep = dataclasses.replace(STILL, creep_um_per_min=120.0)
    v_um_s = _velocity_um_s(scanner(creep, seed=5))[2]
    assert abs(v_um_s) > 1.0, v_um_s  # this seed's creep direction is mostly axial
    t, dz = motion_series(creep if on else STILL, seed=5)
    slope = float(np.polyfit(t, dz, 1)[0])
    assert (slope == pytest.approx(v_um_s, rel=0.1)) == on, (slope, v_um_s)


def _velocity_um_s(oct_: SimulatedOct) -> npt.NDArray[np.float64]:
    """The creep's velocity from the scanner's drift at two rig times."""
    before = oct_.drift_mm()
    oct_.clock.advance(1.0)
    after = oct_.drift_mm()
    return (after - before) * 1000.0


def test_motion_overrides_refuse_unknown_keys_in_words() -> None:
    base = RigRealism().motion
    assert base == ScanMotion()
    assert base.with_overrides({"vibration_um": 1.0}).vibration_um == 1.0
    with pytest.raises(ValueError, match=r"unknown motion key.*vibraton_um"):
        base.with_overrides({"vibraton_um": 1.0})
    with pytest.raises(ValueError, match="not negative"):
        base.with_overrides({"settle_um": -1.0})


def test_a_rig_takes_a_trials_motion_over_its_defaults() -> None:
    """``SimulatedRig.set_motion``: an ``artefacts.motion`` object over the rig's defaults
    (each call from the defaults, not from the last trial's), kept across sessions."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=0, realism="rig")
    assert rig.set_motion({"vibration_um": 1.0, "creep_um_per_min": 3.0}).vibration_um == 1.0
    assert rig.set_motion({"settle_um": 2.0}) == dataclasses.replace(ScanMotion(), settle_um=2.0)
    rig.new_session()
    assert rig.scanner.acquire().metadata["motion"]["settle_um"] == 2.0
    with pytest.raises(ValueError, match="unknown motion key"):
        rig.set_motion({"vibration": 1.0})


def test_an_artefacts_motion_replaces_the_keys_it_gives() -> None:
    """A session's ``artefacts.motion`` (``SimulatedOct.set_artefacts``): the keys given over
    the rig's defaults, on its coarser patterns too; artefacts without a motion: the
    defaults again."""
    from server.devices.sim.artefacts import parse_artefacts

    rig = SimulatedRig(preset="quarter", sample="fly", seed=0, realism="rig")
    rig.scanner.set_artefacts(parse_artefacts({"motion": {"vibration_um": 1.0, "settle_um": 0}}))
    expected = dataclasses.replace(ScanMotion(), vibration_um=1.0, settle_um=0.0)
    assert rig.scanner.acquire().metadata["motion"] == dataclasses.asdict(expected)
    coarse = rig.scanner.patterns[1]
    assert rig.scanner.acquire_pattern(coarse).metadata["motion"]["vibration_um"] == 1.0
    rig.scanner.set_artefacts(parse_artefacts({"mirror": True}))
    assert rig.scanner.acquire().metadata["motion"] == dataclasses.asdict(ScanMotion())


def test_ideal_has_no_motion() -> None:
    """``ideal`` ignores the motion: the same bytes with it and without it."""
    a = SimulatedOct(Scene(), preset=GRID, seed=3, timing=TIMING)
    b = SimulatedOct(Scene(), preset=GRID, seed=3, timing=TIMING)
    b.set_motion(ScanMotion(vibration_um=5.0))
    assert np.array_equal(a.acquire().data, b.acquire().data)
