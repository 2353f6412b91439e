"""The Thorlabs SDK adapter (issue 10, point 4; its scan patterns: issue 11, point 1) against a
fake ``pyspectralradar`` with the same API surface (the real SDK ships with ThorImage OCT; the
driver is untested on hardware)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from kits import fake_pyspectralradar as fake

from server.devices.clock import SimulatedClock
from server.devices.interfaces import DeviceError, OctScanner, PatternScanner, scan_patterns
from server.devices.presets import PRESETS
from server.devices.sim.oct_model import TELESTO_II
from server.devices.thorlabs.patterns import RegionPattern
from server.devices.thorlabs.spectralradar import ThorlabsScanner

FOV_MM = (2.0, 1.5, 0.0553)
SHAPE = (8, 5, 16)  # nx, ny, nz


@pytest.fixture
def sdk(monkeypatch):
    return fake.install(monkeypatch)


def test_acquires_a_volume_of_the_configured_fov_in_our_axis_order_and_units(sdk) -> None:
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)
    assert isinstance(scanner, OctScanner)
    assert (scanner.name, scanner.simulated, scanner.connected) == (
        "thorlabs-spectralradar",
        False,
        False,  # the device opens on connect() / the first acquire
    )
    volume = scanner.acquire()
    assert scanner.connected
    # The SDK was asked for the FOV and grid: x range and A-scans, y range and B-scans.
    (_, args), *_ = [c for c in fake.CALLS if c[0] == "create_volume_pattern"]
    assert args[:4] == (2.0, 8, 1.5, 5)
    assert args[4] is fake.ApodizationType.EACH_BSCAN
    assert args[5] is fake.AcquisitionOrder.ACQ_ORDER_ALL
    assert [c[0] for c in fake.CALLS].count("stop") == 1  # every start is stopped
    # (x, y, z) with the SDK's [z, x, y] reordered; µm; counts through the 0–70 dB window.
    assert volume.shape == SHAPE and volume.data.dtype == np.uint8
    np.testing.assert_allclose(volume.voxel_size_um, (250.0, 300.0, 0.0553e3 / 16))
    x, y, z = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    expected = np.floor(fake.db_value(z, x, y) * 255.0 / 70.0 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(volume.data, expected)
    assert volume.metadata["driver"] == "thorlabs-spectralradar"
    assert volume.metadata["acquisition_s"] >= 0.0
    scanner.acquire()
    assert [c[0] for c in fake.CALLS].count("OCTSystem") == 1  # opened once


def test_without_the_sdk_it_says_how_to_install_it(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pyspectralradar", None)  # import fails
    with pytest.raises(DeviceError, match="ships with ThorImage OCT"):
        ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)


def test_sdk_failures_become_device_errors(sdk) -> None:
    fake.STATE["fail_open"] = True
    with pytest.raises(DeviceError, match=r"could not open the device .*ThorImage OCT is closed"):
        ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE).acquire()
    fake.STATE["fail_open"] = False
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)
    scanner.connect()
    fake.STATE["fail_start"] = True
    with pytest.raises(DeviceError, match=r"acquisition failed .*frame grabber timeout"):
        scanner.acquire()


def test_a_depth_the_device_does_not_deliver_is_refused(sdk) -> None:
    fake.STATE["depth_pixels"] = 32
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)
    with pytest.raises(DeviceError, match=r"depth to the device's depth pixels \(32\)"):
        scanner.acquire()
    with pytest.raises(DeviceError, match="use 0"):
        ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE, device_index=1)
    with pytest.raises(ValueError, match="fov_mm"):
        ThorlabsScanner(fov_mm=(1.0, 0.0, 1.0), shape=SHAPE)


# -- scan patterns (issue 11, point 1) ---------------------------------------------------------


def _created() -> list[tuple[float, int, float, int]]:
    return [args[:4] for name, args in fake.CALLS if name == "create_volume_pattern"]


def _shifts() -> list[tuple[float, float]]:
    return [args for name, args in fake.CALLS if name == "shift"]


def test_its_patterns_are_the_configured_grid_and_coarser_ones_over_the_same_field(sdk) -> None:
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE, pattern_name="quarter")
    assert isinstance(scanner, PatternScanner)
    patterns = scan_patterns(scanner)
    assert [(p.name, p.shape) for p in patterns] == [
        ("quarter", (8, 5, 16)),
        ("quarter/2", (4, 2, 16)),  # round(2.5): the simulator's rounding
        ("quarter/4", (2, 1, 16)),
    ]
    for p in patterns:
        np.testing.assert_allclose(p.fov_mm, FOV_MM, rtol=1e-12)
    # Each one is a volume pattern over the configured ranges, made once (the configured one
    # at connect), never shifted; the volume has that grid's shape and pitch.
    for p in (*patterns, *patterns):
        volume = scanner.acquire_pattern(p)
        nx, ny, nz = p.shape
        assert volume.shape == p.shape and volume.metadata["pattern"] == p.name
        np.testing.assert_allclose(volume.voxel_size_um, (2000 / nx, 1500 / ny, 55.3 / nz))
        x, y, z = np.meshgrid(*(np.arange(n) for n in p.shape), indexing="ij")
        expected = np.floor(fake.db_value(z, x, y) * 255.0 / 70.0 + 0.5).astype(np.uint8)
        np.testing.assert_array_equal(volume.data, expected)
        assert volume.metadata["origin_mm"] == [0.0, 0.0, 0.0]
    assert _created() == [(2.0, 8, 1.5, 5), (2.0, 4, 1.5, 2), (2.0, 2, 1.5, 1)]
    assert _shifts() == []
    assert (
        [c[0] for c in fake.CALLS].count("start") == 6 == [c[0] for c in fake.CALLS].count("stop")
    )


def test_acquisition_time_is_the_ascans_over_the_line_rate_plus_flyback(sdk) -> None:
    """The device's line rate (48 kHz here) and the probe's fly-back (0.2 ms) once connected;
    the rig clock advances by each pattern's time."""
    clock = SimulatedClock()
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE, clock=clock)
    scanner.connect()
    assert scanner.timing_source == "device: line rate, fly-back"
    total_s = 0.0
    for p in scanner.patterns:
        nx, ny, _ = p.shape
        expected_s = ny * (nx / 48_000.0 + 2e-4)  # ny B-scans of nx A-scans, a fly-back each
        assert scanner.acquisition_s(p) == pytest.approx(expected_s, rel=1e-12)
        volume = scanner.acquire_pattern(p)
        assert volume.metadata["expected_acquisition_s"] == pytest.approx(expected_s)
        assert volume.metadata["timing"]["line_rate_hz"] == 48_000.0
        total_s += expected_s
    assert clock.now_s() == pytest.approx(total_s)


def test_without_the_timing_properties_it_is_the_telesto_ii_and_its_own_field(sdk) -> None:
    """An SDK that does not report them: 76 kHz and one line period of fly-back (the paper's
    full grid in the simulator's 2.374 s), and nothing beyond the configured field reachable."""
    fake.STATE["properties"] = False
    full = PRESETS["full"]
    scanner = ThorlabsScanner(fov_mm=full.fov_mm, shape=full.shape, pattern_name="full")
    fake.STATE["depth_pixels"] = full.shape[2]
    scanner.connect()
    assert scanner.timing_source == "default (Telesto-II)"
    assert scanner.acquisition_s() == pytest.approx(450 * 401 / 76_000.0)  # 2.374 s
    assert scanner.acquisition_s() == pytest.approx(TELESTO_II.acquisition_s(full.shape))
    # The coarsest grid (100 x 112 A-scans: round(112.5)) in 0.149 s: 16x less.
    assert scanner.patterns[-1].shape == (100, 112, 1024)
    assert scanner.acquisition_s(scanner.patterns[-1]) == pytest.approx(112 * 101 / 76_000.0)
    assert scanner.reach_mm == pytest.approx(full.fov_mm[:2])
    wider = RegionPattern.over(
        name="wide", origin_mm=(-1.0, 0.0), size_mm=(10.0, 9.0), ascans=(50, 45), like=full
    )
    with pytest.raises(ValueError, match=r"beyond the probe's ±4\.000 mm"):
        scanner.acquire_pattern(wider)


def test_a_region_of_interest_is_the_volume_pattern_shifted_to_its_centre(sdk) -> None:
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)
    own = scanner.patterns[0]
    roi = RegionPattern.over(
        name="roi", origin_mm=(1.0, 0.25), size_mm=(1.0, 0.5), ascans=(4, 2), like=own
    )
    volume = scanner.acquire_pattern(roi)
    # 1 x 0.5 mm in 4 x 2 A-scans; its centre (1.5, 0.5) in the oct frame is (0.5, -0.25) mm
    # from the optical axis (the configured 2 x 1.5 mm field is centred on it).
    assert _created()[-1] == (1.0, 4, 0.5, 2)
    assert _shifts() == [pytest.approx((0.5, -0.25))]
    assert volume.shape == (4, 2, 16)
    np.testing.assert_allclose(volume.voxel_size_um, (250.0, 250.0, 55.3 / 16))
    assert volume.metadata["origin_mm"] == [1.0, 0.25, 0.0]
    np.testing.assert_allclose(volume.metadata["fov_mm"], (1.0, 0.5, 0.0553))
    scanner.acquire_pattern(roi)
    assert len(_shifts()) == 1  # the shifted SDK pattern is kept, not shifted again
    # A field wider than the configured one, centred on the axis: within the probe's 10 mm.
    wide = RegionPattern.over(
        name="wide", origin_mm=(-1.0, -1.0), size_mm=(4.0, 3.5), ascans=(8, 7), like=own
    )
    assert scanner.acquire_pattern(wide).shape == (8, 7, 16)
    assert _created()[-1] == (4.0, 8, 3.5, 7) and len(_shifts()) == 1  # centred: no shift


def test_patterns_the_probe_cannot_scan_are_refused_in_words(sdk) -> None:
    fake.STATE["range_max_mm"] = (3.0, 3.0)
    scanner = ThorlabsScanner(fov_mm=FOV_MM, shape=SHAPE)
    own = scanner.patterns[0]
    beyond = RegionPattern.over(
        name="edge", origin_mm=(2.0, 0.0), size_mm=(1.5, 1.5), ascans=(3, 3), like=own
    )
    with pytest.raises(ValueError, match=r"'edge' spans \+1\.000 to \+2\.500 mm along x .*±1\.500"):
        scanner.acquire_pattern(beyond)
    deeper = RegionPattern.over(
        name="deep", origin_mm=(0.0, 0.0), size_mm=(1.0, 1.0), ascans=(2, 2), like=PRESETS["full"]
    )
    with pytest.raises(ValueError, match="keep the configured depth sampling"):
        scanner.acquire_pattern(deeper)
    with pytest.raises(ValueError, match=r"takes the patterns configured, configured/2, .*'full'"):
        scanner.acquire_pattern(PRESETS["full"])
    assert "start" not in [c[0] for c in fake.CALLS]  # nothing was scanned


def test_a_thorlabs_rig_offers_the_presets_patterns(tmp_path: Path, sdk) -> None:
    from server.rigs import connect_rig, load_rig_file

    path = tmp_path / "rig.toml"
    path.write_text(
        '[rig]\nid = "telesto-1"\n[scanner]\ndriver = "thorlabs"\npreset = "quarter"\n'
        "[calibration]\nT_oct_base = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]\n"
    )
    with connect_rig(load_rig_file(path)) as rig:
        patterns = scan_patterns(rig.scanner)
        assert [p.name for p in patterns] == ["quarter", "quarter/2", "quarter/4"]
        assert patterns[0].shape == rig.preset.shape
        np.testing.assert_allclose(patterns[0].voxel_size_um, rig.preset.voxel_size_um)
