"""A stand-in for Thorlabs' ``pyspectralradar`` with the API surface ``ThorlabsScanner`` uses
(``OCTSystem``, ``RawData``, ``RealData``, ``pyspectralradar.types``), for tests on machines
without the SDK. ``install()`` puts it into ``sys.modules`` as ``pyspectralradar``.

Its "device" renders a volume whose dB value encodes each voxel's position,
``db(z, x, y) = 1 + 0.01·z + 0.1·x + 1·y`` (bounded to stay inside 0–70 dB on small grids),
returned by ``RealData.to_numpy()`` indexed ``[z, x, y]`` as the SDK does, so a test can check
the driver's reordering. It records the calls it got in ``CALLS``. Its probe and device report
the properties the driver reads (``STATE``: scan range, fly-back time, line rate), or, with
``STATE["properties"] = False``, raise as an SDK without them would.
"""

from __future__ import annotations

import enum
import sys
import types as pytypes
from typing import Any

import numpy as np

CALLS: list[tuple[str, Any]] = []
DEFAULT_STATE: dict[str, Any] = {
    "depth_pixels": 16,
    "fail_start": False,
    "fail_open": False,
    "properties": True,
    "range_max_mm": (10.0, 10.0),
    "flyback_s": 2e-4,
    "line_rate_hz": 48_000.0,
}
STATE: dict[str, Any] = dict(DEFAULT_STATE)


def db_value(z: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 1.0 + 0.01 * z + 0.1 * x + 1.0 * y


class AcqType(enum.Enum):
    ASYNC_FINITE = 0
    ASYNC_CONTINUOUS = 1


class ApodizationType(enum.Enum):
    ONE_FOR_ALL = 0
    EACH_BSCAN = 1


class AcquisitionOrder(enum.Enum):
    FRAME_BY_FRAME = 0
    ACQ_ORDER_ALL = 1


class ScanPattern:
    def __init__(self, range_x: float, n_x: int, range_y: float, n_y: int) -> None:
        self.range_x, self.n_x, self.range_y, self.n_y = range_x, n_x, range_y, n_y
        self.shift_mm = (0.0, 0.0)

    def shift(self, shift_x: float, shift_y: float) -> None:
        """Relative to where it is (C: ``shiftScanPattern``)."""
        CALLS.append(("shift", (shift_x, shift_y)))
        self.shift_mm = (self.shift_mm[0] + shift_x, self.shift_mm[1] + shift_y)


def _reported(key: str, index: int | None = None) -> float:
    if not STATE["properties"]:
        raise RuntimeError("fake: property not available")
    value = STATE[key]
    return float(value if index is None else value[index])


class _ProbeProperties:
    def get_range_max_x(self) -> float:
        return _reported("range_max_mm", 0)

    def get_range_max_y(self) -> float:
        return _reported("range_max_mm", 1)

    def get_flyback_time_sec(self) -> float:
        return _reported("flyback_s")


class _DeviceProperties:
    def get_line_rate_hz(self) -> float:
        return _reported("line_rate_hz")


class _ScanPatternFactory:
    def create_volume_pattern(
        self,
        range_x: float,
        size_x: int,
        range_y: float,
        size_y: int,
        apodization: ApodizationType,
        order: AcquisitionOrder,
    ) -> ScanPattern:
        CALLS.append(
            ("create_volume_pattern", (range_x, size_x, range_y, size_y, apodization, order))
        )
        return ScanPattern(range_x, size_x, range_y, size_y)


class _Probe:
    scan_pattern = _ScanPatternFactory()
    properties = _ProbeProperties()


class _ProbeFactory:
    def create_default(self) -> _Probe:
        CALLS.append(("create_default", None))
        return _Probe()


class RawData:
    def __init__(self) -> None:
        self.pattern: ScanPattern | None = None


class RealData:
    def __init__(self) -> None:
        self._array: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        assert self._array is not None
        return self._array.shape

    def to_numpy(self) -> np.ndarray:
        assert self._array is not None, "processing never ran"
        return self._array.copy()


class _Acquisition:
    def __init__(self) -> None:
        self.running: ScanPattern | None = None

    def start(self, pattern: ScanPattern, acq_type: AcqType) -> None:
        CALLS.append(("start", acq_type))
        if STATE["fail_start"]:
            raise RuntimeError("fake: frame grabber timeout")
        self.running = pattern

    def get_raw_data(self, buffer: RawData) -> None:
        assert self.running is not None, "get_raw_data before start"
        buffer.pattern = self.running

    def stop(self) -> None:
        CALLS.append(("stop", None))
        self.running = None


class _Device:
    def __init__(self) -> None:
        self.acquisition = _Acquisition()
        self.properties = _DeviceProperties()


class _Processing:
    def __init__(self) -> None:
        self._out: RealData | None = None

    def set_data_output(self, data: RealData) -> None:
        self._out = data

    def execute(self, raw: RawData) -> None:
        assert self._out is not None and raw.pattern is not None
        p = raw.pattern
        z, x, y = np.meshgrid(
            np.arange(STATE["depth_pixels"]), np.arange(p.n_x), np.arange(p.n_y), indexing="ij"
        )
        self._out._array = db_value(z, x, y).astype(np.float32)  # [z, x, y]


class _ProcessingFactory:
    def from_device(self) -> _Processing:
        return _Processing()


class OCTSystem:
    def __init__(self) -> None:
        CALLS.append(("OCTSystem", None))
        if STATE["fail_open"]:
            raise RuntimeError("fake: no device found")
        self.dev = _Device()
        self.probe_factory = _ProbeFactory()
        self.processing_factory = _ProcessingFactory()


def install(monkeypatch: Any) -> pytypes.ModuleType:
    """Register this module as ``pyspectralradar`` (and ``.types``) for one test."""
    CALLS.clear()
    STATE.clear()
    STATE.update(DEFAULT_STATE)
    types_mod = pytypes.ModuleType("pyspectralradar.types")
    for cls in (AcqType, ApodizationType, AcquisitionOrder):
        setattr(types_mod, cls.__name__, cls)
    sdk = pytypes.ModuleType("pyspectralradar")
    for name in ("OCTSystem", "RawData", "RealData"):
        setattr(sdk, name, globals()[name])
    sdk.types = types_mod  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "pyspectralradar", sdk)
    monkeypatch.setitem(sys.modules, "pyspectralradar.types", types_mod)
    return sdk
