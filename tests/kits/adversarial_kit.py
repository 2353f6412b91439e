"""Adversarial volumes for the loop's verdicts (issue 21, point 3): a test-double scanner that
wraps a simulated rig's scanner and transforms every volume it returns.

Each transform models what a real SD-OCT rig can show and the simulator does not (yet):
a line at a fixed depth in every A-scan (the DC/autocorrelation line, fixed-pattern noise), a
bright flat interface spanning the field (a coverslip, a dish), a blank or saturated volume,
a mirror image, half the field dark (another sample put back is the rig's own business:
``Trial.repositioned_sample``). Intensities are set in dB over the volume's own noise floor,
through the log compression its metadata names (``db_window``, ``noise_floor_db``), so a
transform means the same at every preset.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import OctScanner, Volume
from server.devices.presets import ScanPreset

Transform = Callable[[Volume], Volume]

#: The simulator's display window when a volume's metadata does not say (dB re the floor).
_DEFAULT_WINDOW_DB = (-10.0, 60.0)


def _window_db(volume: Volume) -> tuple[float, float, float]:
    """(dB of byte 0, dB of byte 255, the noise floor's mean in dB) of ``volume``."""
    lo, hi = volume.metadata.get("db_window", _DEFAULT_WINDOW_DB)
    return float(lo), float(hi), float(volume.metadata.get("noise_floor_db", 0.0))


def _to_linear(volume: Volume, data: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
    """Bytes to linear intensity in noise-floor units (the simulator's log compression)."""
    lo, hi, floor = _window_db(volume)
    db = lo + data.astype(np.float32) * np.float32((hi - lo) / 255.0) - np.float32(floor)
    return np.power(np.float32(10.0), db / np.float32(10.0))


def _to_bytes(volume: Volume, linear: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    lo, hi, floor = _window_db(volume)
    db = 10.0 * np.log10(np.maximum(linear, 1e-12)) + floor
    return np.clip(np.rint((db - lo) * 255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def _replaced(volume: Volume, data: npt.NDArray[Any]) -> Volume:
    """``volume`` with ``data`` in its place, in its dtype."""
    same: npt.NDArray[np.uint8] = np.ascontiguousarray(data, dtype=volume.data.dtype)
    return dataclasses.replace(volume, data=same)


def _depth_slab(volume: Volume, depth_mm: float, thickness_um: float) -> slice:
    """The depth samples of a thin interface at ``depth_mm`` (at least two: a surface needs a
    run of two samples above the threshold, ``SegmentationParams.run_length``)."""
    dz_um = volume.voxel_size_um[2]
    k = round(depth_mm * 1000.0 / dz_um)
    n = max(2, int(np.ceil(thickness_um / dz_um)))
    nz = volume.shape[2]
    k = min(max(k, 0), nz - n)
    return slice(k, k + n)


def bright_line(
    depth_mm: float, *, db_over_floor: float = 12.0, thickness_um: float = 10.0
) -> Transform:
    """A line at a fixed depth in every A-scan (the DC/autocorrelation line, fixed-pattern
    noise): ``db_over_floor`` of intensity added to each sample at that depth."""

    def transform(volume: Volume) -> Volume:
        data = volume.data.copy()
        z = _depth_slab(volume, depth_mm, thickness_um)
        linear = _to_linear(volume, data[:, :, z]) + np.float32(10.0 ** (db_over_floor / 10.0))
        data[:, :, z] = _to_bytes(volume, linear)
        return _replaced(volume, data)

    return transform


def coverslip(
    depth_mm: float,
    *,
    db_over_floor: float = 35.0,
    thickness_mm: float = 0.17,
    refractive_index: float = 1.5,
    only: bool = False,
) -> Transform:
    """A coverslip spanning the field at ``depth_mm``: its two faces, ``thickness_mm`` of
    glass apart (optically x ``refractive_index``), each a bright flat return of
    ``db_over_floor`` (``only``: with nothing of the sample left in view)."""
    top = bright_line(depth_mm, db_over_floor=db_over_floor)
    bottom_mm = depth_mm + thickness_mm * refractive_index
    bottom = bright_line(bottom_mm, db_over_floor=db_over_floor - 3.0)
    return chain(blank(), top, bottom) if only else chain(top, bottom)


def blank(seed: int = 0) -> Transform:
    """Nothing in view: every sample is the noise floor's (exponential intensity, as the
    simulator's background)."""
    rng = np.random.default_rng(seed)

    def transform(volume: Volume) -> Volume:
        noise = rng.exponential(1.0, size=volume.shape).astype(np.float32)
        return _replaced(volume, _to_bytes(volume, noise))

    return transform


def all_surface(db_over_floor: float = 30.0) -> Transform:
    """A saturated or mis-set scanner: every sample of every A-scan bright."""

    def transform(volume: Volume) -> Volume:
        linear = np.full(volume.shape, 10.0 ** (db_over_floor / 10.0), dtype=np.float32)
        return _replaced(volume, _to_bytes(volume, linear))

    return transform


def mirrored(axis: int = 0) -> Transform:
    """The volume mirrored along a lateral axis: the sample's mirror image (chirality
    reversed), as a flipped scan direction would show it."""

    def transform(volume: Volume) -> Volume:
        return _replaced(volume, np.flip(volume.data, axis=axis))

    return transform


def half_dark(*, at_mm: float, axis: int = 0, seed: int = 0) -> Transform:
    """The field beyond ``at_mm`` along ``axis`` (in the oct frame, absolute: a window keeps
    it) shows only noise: put through the sample's middle, half the sample is missing."""
    rng = np.random.default_rng(seed)

    def transform(volume: Volume) -> Volume:
        data = volume.data.copy()
        pitch_mm = volume.voxel_size_um[axis] / 1000.0
        centres = volume.origin_mm[axis] + (np.arange(volume.shape[axis]) + 0.5) * pitch_mm
        dark = np.flatnonzero(centres > at_mm)
        index: list[Any] = [slice(None)] * 3
        index[axis] = dark
        shape = list(volume.shape)
        shape[axis] = len(dark)
        noise = rng.exponential(1.0, size=shape).astype(np.float32)
        data[tuple(index)] = _to_bytes(volume, noise)
        return _replaced(volume, data)

    return transform


def chain(*transforms: Transform) -> Transform:
    """The transforms one after the other."""

    def transform(volume: Volume) -> Volume:
        for t in transforms:
            volume = t(volume)
        return volume

    return transform


class TransformingScanner:
    """A scanner whose every volume (each pattern and window too) comes out of ``transform``:
    the wrapped scanner's patterns, regions and rig clock, so the loop cannot tell it apart."""

    def __init__(self, scanner: OctScanner, transform: Transform) -> None:
        self.inner = scanner
        self.transform = transform
        self.name = f"{scanner.name} (transformed)"
        self.simulated = True
        self.acquisitions = 0

    def __getattr__(self, name: str) -> Any:  # clock, takes_regions, session, …
        return getattr(self.inner, name)

    @property
    def connected(self) -> bool:
        return self.inner.connected

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.inner.shape

    @property
    def voxel_size_um(self) -> tuple[float, float, float]:
        return self.inner.voxel_size_um

    @property
    def patterns(self) -> tuple[ScanPreset, ...]:
        return self.inner.patterns  # type: ignore[attr-defined, no-any-return]

    def acquire(self) -> Volume:
        self.acquisitions += 1
        return self.transform(self.inner.acquire())

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        self.acquisitions += 1
        return self.transform(self.inner.acquire_pattern(pattern))  # type: ignore[attr-defined]
