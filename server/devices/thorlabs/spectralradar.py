"""Thorlabs spectral-domain OCT (Telesto, Ganymede, Vega…) through Thorlabs' own Python SDK,
``pyspectralradar``: a ``PatternScanner`` acquiring one volume per ``acquire`` (the configured
field of view and grid) or ``acquire_pattern`` (a coarser grid over the same field, or a
region of interest / wider field as ``patterns.RegionPattern``; see ``patterns.py``).

UNTESTED ON HARDWARE. ``pyspectralradar`` ships with ThorImage OCT (5.x and later, Windows;
it is not on PyPI) and is imported only when this driver is built; the tests run it against
a fake module with the same API surface (``tests/kits/fake_pyspectralradar.py``). The calls are the
ones Thorlabs' SDK examples make for a volume:

    system = OCTSystem(); dev = system.dev
    probe = system.probe_factory.create_default()
    proc = system.processing_factory.from_device()
    pattern = probe.scan_pattern.create_volume_pattern(range_x_mm, n_x, range_y_mm, n_y,
        ApodizationType.EACH_BSCAN, AcquisitionOrder.ACQ_ORDER_ALL)
    dev.acquisition.start(pattern, AcqType.ASYNC_FINITE)
    dev.acquisition.get_raw_data(buffer=raw); proc.set_data_output(volume); proc.execute(raw)
    dev.acquisition.stop()
    volume.to_numpy()   # float32 dB, indexed [z, x, y] (depth, fast, slow)

and, for a region of interest, ``pattern.shift(dx_mm, dy_mm)`` (C: ``shiftScanPattern``) on the
new pattern. Each pattern's SDK object is made once and kept until ``close``.

Frames and units: x is the fast (B-scan) axis, y the slow one, z depth, as octservo's ``oct``
frame; the pattern is centred on the probe's optical axis, so the oct frame's origin (the
first voxel's corner) sits at (-fov_x/2, -fov_y/2) from it, at the top of the depth range.
Lateral pitch is range / A-scans (the Header.xml convention); the depth pitch is
``fov_mm[2] / nz``, where ``nz`` must be the depth pixels the device delivers (half its
spectrum elements) and ``fov_mm[2]`` the depth range in the sample as ThorImage reports it
(the paper's Telesto-II: 3.54 mm over 1024 pixels). The intensity (dB) becomes counts
through the same window as ``.oct`` files (``server.devices.files.octfile``).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import importlib
import math
import threading
import time
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import numpy as np

from server.devices.clock import WallClock
from server.devices.files.octfile import DEFAULT_DB_WINDOW, db_to_counts
from server.devices.interfaces import AcquisitionKind, DeviceError, RigClock, Volume
from server.devices.lifecycle import Lifecycle, LifecycleDevice
from server.devices.presets import ScanPreset
from server.devices.sim.oct_model import ScanTiming
from server.devices.thorlabs.patterns import (
    RegionPattern,
    centre_offset_mm,
    loop_patterns,
    reach_from_sdk,
    timing_from_sdk,
    why_not,
)

INSTALL_HINT = (
    "the Thorlabs driver needs pyspectralradar, Thorlabs' Python SDK: it ships with ThorImage "
    "OCT (not on PyPI); install ThorImage OCT with its Python SDK and pip install its "
    'pyspectralradar wheel into this environment, or use scanner.driver = "sim" / "replay"'
)


def _import_sdk() -> tuple[ModuleType, ModuleType]:
    try:
        sdk = importlib.import_module("pyspectralradar")
        types = importlib.import_module("pyspectralradar.types")
    except ImportError as exc:
        raise DeviceError(f"{INSTALL_HINT} ({exc})") from None
    return sdk, types


class ThorlabsScanner(LifecycleDevice):
    """``PatternScanner`` over ``pyspectralradar`` (see the module docstring; untested on
    hardware).

    ``fov_mm``: (x, y, z) extent in mm; ``shape``: (nx, ny, nz) voxels; ``pattern_name``: the
    configured grid's name (the preset's). The SDK is imported here (a ``DeviceError`` saying
    how to install it when absent); the device opens on ``connect()`` or the first
    acquisition. ``device_index``: pyspectralradar opens the one device of the machine, so
    only 0 is accepted. ``timing``: None reads the line rate and fly-back from the device at
    connect (``patterns.timing_from_sdk``). Rig time is the wall clock unless ``clock`` says
    otherwise; each acquisition advances it by its pattern's acquisition time (a wall clock
    has already moved). Its ``state``: ``disconnected`` until the device opens, ``ready``
    once its probe, processing and configured pattern are made, ``active`` while it
    acquires, ``disconnected`` again once closed."""

    name: str = "thorlabs-spectralradar"
    simulated: bool = False
    takes_regions: bool = True
    """``acquire_pattern`` takes a ``RegionPattern`` within the probe's range."""

    def __init__(
        self,
        *,
        fov_mm: tuple[float, float, float],
        shape: tuple[int, int, int],
        pattern_name: str = "configured",
        device_index: int = 0,
        clock: RigClock | None = None,
        db_window: tuple[float, float] = DEFAULT_DB_WINDOW,
        timing: ScanTiming | None = None,
    ) -> None:
        fov = tuple(float(f) for f in fov_mm)
        dims = tuple(int(n) for n in shape)
        if len(fov) != 3 or not all(math.isfinite(f) and f > 0 for f in fov):
            raise ValueError(f"fov_mm is three positive extents in mm, got {fov_mm}")
        if len(dims) != 3 or min(dims) < 1:
            raise ValueError(f"shape is three positive voxel counts (nx, ny, nz), got {shape}")
        if device_index != 0:
            raise DeviceError(
                f"device_index {device_index}: pyspectralradar opens the single OCT device of "
                "this machine; use 0"
            )
        self._sdk, self._types = _import_sdk()
        self.fov_mm: tuple[float, float, float] = fov
        self._shape: tuple[int, int, int] = dims
        self.device_index = device_index
        self.clock: RigClock = WallClock() if clock is None else clock
        self.db_window = db_window
        self._own = ScanPreset(pattern_name, dims, self.voxel_size_um)
        self._patterns = loop_patterns(self._own)
        self._given_timing = timing
        self.timing: ScanTiming = timing or ScanTiming()
        """A-scan rate and fly-back (the device's once connected, unless given)."""
        self.timing_source = "given" if timing is not None else "default (Telesto-II)"
        self.reach_mm: tuple[float, float] = self._own.fov_mm[:2]
        """The probe's scan range along x, y (mm), read at connect."""
        self._lock = threading.Lock()
        self._system: Any = None
        self._dev: Any = None
        self._probe: Any = None
        self._proc: Any = None
        self._sdk_patterns: dict[ScanPreset, Any] = {}
        self._count = 0
        self._life = Lifecycle(
            device="Thorlabs OCT", not_ready="Thorlabs OCT: the device is not open"
        )

    # --- OctScanner -------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._shape

    @property
    def voxel_size_um(self) -> tuple[float, float, float]:
        (fx, fy, fz), (nx, ny, nz) = self.fov_mm, self._shape
        return fx * 1000.0 / nx, fy * 1000.0 / ny, fz * 1000.0 / nz

    @property
    def patterns(self) -> tuple[ScanPreset, ...]:
        """The grids the loop may ask for: the configured one, then 2x and 4x fewer A-scans
        per lateral axis over the same field (``acquire_pattern`` also takes a
        ``RegionPattern`` within the probe's range)."""
        return self._patterns

    def acquisition_s(self, pattern: ScanPreset | None = None) -> float:
        """Expected time of one acquisition of ``pattern`` (the configured grid by default):
        its A-scans over the line rate plus a fly-back per B-scan."""
        return self.timing.acquisition_s((pattern or self._own).shape)

    def connect(self) -> None:
        """Open the device, its default probe and processing, read its timing and the probe's
        range, and build the configured volume pattern."""
        with self._lock:
            self._connect_locked()

    def _connect_locked(self) -> None:
        if self._dev is not None:
            return
        try:
            system = self._sdk.OCTSystem()
            dev = system.dev
            probe = system.probe_factory.create_default()
            proc = system.processing_factory.from_device()
            own = self._sdk_pattern(probe, self._own)
        except Exception as exc:  # the SDK raises its own kinds; the loop needs a DeviceError
            raise DeviceError(
                f"Thorlabs OCT: could not open the device ({exc}); check that ThorImage OCT is "
                "closed (it holds the device), the scanner is on and its USB link connected"
            ) from None
        if self._given_timing is None:
            self.timing, self.timing_source = timing_from_sdk(dev, probe)
        self.reach_mm = reach_from_sdk(probe, self._own)
        self._system, self._dev, self._probe, self._proc = system, dev, probe, proc
        self._sdk_patterns = {self._own: own}
        self._life.linked()  # open, and configured: its probe, processing and pattern made
        self._life.configured()

    def _sdk_pattern(self, probe: Any, pattern: ScanPreset) -> Any:
        """``pattern`` as a SpectralRadar volume pattern: its ranges and A-scans, centred on
        the optical axis, then shifted to a region's centre."""
        nx, ny, _ = pattern.shape
        # A grid over the configured field spans exactly its ranges (no rounding of n x pitch).
        region = isinstance(pattern, RegionPattern)
        range_x, range_y, _ = pattern.fov_mm if region else self.fov_mm
        t = self._types
        made = probe.scan_pattern.create_volume_pattern(
            range_x,
            nx,
            range_y,
            ny,
            t.ApodizationType.EACH_BSCAN,
            t.AcquisitionOrder.ACQ_ORDER_ALL,
        )
        dx, dy = centre_offset_mm(pattern, self._own)
        if dx != 0.0 or dy != 0.0:
            made.shift(dx, dy)
        return made

    def close(self) -> None:
        """Release the SDK objects (in reverse order, as Thorlabs' examples do)."""
        with self._lock:
            self._sdk_patterns = {}
            self._proc = self._probe = self._dev = self._system = None
            self._life.unlinked(forget=True)

    def acquire(self) -> Volume:
        """One volume of the configured grid (blocking): raw spectra of the whole pattern,
        processed to dB by the SDK, reordered to (x, y, z) and mapped to counts."""
        return self._acquire(self._own)

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        """One volume on ``pattern``: one of ``patterns``, or a ``RegionPattern`` the probe
        reaches with the configured depth sampling (ValueError for another, saying why)."""
        if pattern not in self._patterns and not isinstance(pattern, RegionPattern):
            names = ", ".join(p.name for p in self._patterns)
            raise ValueError(
                f"this scanner takes the patterns {names} or a RegionPattern, not {pattern.name!r}"
            )
        return self._acquire(pattern)

    @contextlib.contextmanager
    def _acquiring(self) -> Iterator[None]:
        """The lock held, the device open (opened if need be), ``active`` meanwhile."""
        with self._lock:
            self._connect_locked()
            with self._life.activity():
                yield

    def _acquire(self, pattern: ScanPreset) -> Volume:
        with self._acquiring():
            if isinstance(pattern, RegionPattern):
                why = why_not(pattern, configured=self._own, reach_mm=self.reach_mm)
                if why is not None:
                    raise ValueError(why)
            nx, ny, nz = pattern.shape
            try:
                sdk_pattern = self._sdk_patterns.get(pattern)
                if sdk_pattern is None:
                    sdk_pattern = self._sdk_patterns[pattern] = self._sdk_pattern(
                        self._probe, pattern
                    )
            except Exception as exc:
                raise DeviceError(
                    f"Thorlabs OCT: could not make the scan pattern {pattern.name!r} ({exc})"
                ) from None
            start_s = time.monotonic()
            try:
                raw, volume = self._sdk.RawData(), self._sdk.RealData()
                self._dev.acquisition.start(sdk_pattern, self._types.AcqType.ASYNC_FINITE)
                try:
                    self._dev.acquisition.get_raw_data(buffer=raw)
                    self._proc.set_data_output(volume)
                    self._proc.execute(raw)
                finally:
                    self._dev.acquisition.stop()
                db = np.asarray(volume.to_numpy(), dtype=np.float32)
            except Exception as exc:
                raise DeviceError(
                    f"Thorlabs OCT: acquisition failed ({exc}); check the scanner and retry"
                ) from None
            acquisition_s = time.monotonic() - start_s
            self._count += 1
            index = self._count
            expected_s = self.acquisition_s(pattern)
            kind: AcquisitionKind = (
                "window"
                if isinstance(pattern, RegionPattern)
                else "full"
                if pattern == self._own
                else "coarse"
            )
            self.clock.advance(expected_s, cause="acquisition", pattern=kind)
        if db.shape != (nz, nx, ny):
            raise DeviceError(
                f"Thorlabs OCT delivered a {db.shape} (z, x, y) volume, expected {(nz, nx, ny)}; "
                f"set the scanner shape's depth to the device's depth pixels ({db.shape[0]})"
                if db.ndim == 3
                else f"Thorlabs OCT delivered a {db.ndim}-D array, not a volume"
            )
        if not np.isfinite(db).all():
            raise DeviceError("Thorlabs OCT delivered NaN/infinite intensities; retry")
        # [z,x,y] → [x,y,z]; db_to_counts fills a new array, C-ordered (the volume's order)
        data = db_to_counts(np.moveaxis(db, 0, 2), window=self.db_window)
        region = isinstance(pattern, RegionPattern)
        origin = pattern.origin_mm if isinstance(pattern, RegionPattern) else (0.0, 0.0)
        return Volume(
            data=data,
            voxel_size_um=pattern.voxel_size_um,
            acquired_at=dt.datetime.now(dt.UTC),
            origin_mm=(origin[0], origin[1], 0.0),
            metadata={
                "driver": self.name,
                "simulated": False,
                "acquisition": index,
                "pattern": pattern.name,
                "acquisition_s": acquisition_s,
                "expected_acquisition_s": expected_s,
                "timing": {
                    "line_rate_hz": self.timing.line_rate_hz,
                    "flyback_s": self.timing.flyback_s,
                    "source": self.timing_source,
                },
                "fov_mm": list(pattern.fov_mm if region else self.fov_mm),
                # Where this volume's first voxel corner is in the oct frame (x, y, z mm): 0
                # but for a region; the Volume's voxels count from it.
                "origin_mm": [origin[0], origin[1], 0.0],
                "db_window": list(self.db_window),
            },
        )
