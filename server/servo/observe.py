"""Acquire a C-scan here and estimate the sample's pose in it: the one observation the loop,
the reference acquisition, the calibration, the demo and the benchmarks all make.

The platform plane hint comes from the controller's hand-eye estimate and the hexapod's
reported pose (read once the volume is in, where the platform stood while it was taken),
never from a simulator's truth.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import Hexapod, OctScanner, Volume
from server.devices.presets import ScanPreset
from server.estimation.estimator import PlaneHint, PoseEstimate
from server.geometry.transforms import FloatArray

__all__ = ["Acquisition", "Estimates", "Observation", "acquire", "observe", "platform_plane_hint"]


def platform_plane_hint(
    T_oct_base_estimate: npt.ArrayLike, T_base_platform: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The platform's top plane (a point and its unit normal) in the oct frame, as the
    controller believes it: from its hand-eye estimate and the hexapod's reported pose."""
    T_oct_platform = np.asarray(T_oct_base_estimate, float) @ np.asarray(T_base_platform, float)
    return T_oct_platform[:3, 3].copy(), T_oct_platform[:3, 2].copy()


class Estimates(Protocol):
    """What estimates a pose (``PoseEstimator`` and its subclasses; a test's stand-in)."""

    def estimate(
        self,
        volume: Volume,
        *,
        platform_plane_hint: PlaneHint | None = None,
        previous_T_oct_sample: npt.ArrayLike | None = None,
        predicted_T_oct_sample: npt.ArrayLike | None = None,
    ) -> PoseEstimate: ...


@runtime_checkable
class _AcquiresPatterns(Protocol):
    """The one member a pattern needs (``PatternScanner`` asks for the whole port: a wrapper
    or a test double whose patterns the loop takes need not report all of it)."""

    def acquire_pattern(self, pattern: ScanPreset) -> Volume: ...


@dataclasses.dataclass(frozen=True)
class Acquisition:
    """One C-scan and where the controller believes the platform was while it was taken."""

    volume: Volume
    T_base_platform: FloatArray
    """The hexapod's reported pose after the acquisition (4x4, base frame, mm)."""
    hint: tuple[FloatArray, FloatArray]
    """The platform's top plane in the oct frame (``platform_plane_hint``)."""
    acquire_s: float
    """Compute wall seconds of the scanner's acquisition alone."""


@dataclasses.dataclass(frozen=True)
class Observation:
    """An acquisition and the pose estimated in it."""

    acquisition: Acquisition
    estimate: PoseEstimate

    @property
    def volume(self) -> Volume:
        return self.acquisition.volume

    @property
    def timings_s(self) -> dict[str, float]:
        """``acquire`` and the estimator's stages as ``estimate.<stage>`` (a loop record's)."""
        out = {"acquire": self.acquisition.acquire_s}
        out.update({f"estimate.{k}": v for k, v in self.estimate.timings_s.items()})
        return out


def acquire(
    *,
    scanner: OctScanner,
    hexapod: Hexapod,
    T_oct_base_estimate: npt.ArrayLike,
    pattern: ScanPreset | None = None,
) -> Acquisition:
    """Acquire a C-scan now (``pattern``'s grid, or the scanner's configured one for None) and
    the platform plane hint for it. Raises the devices' DeviceError."""
    t0 = time.perf_counter()
    if pattern is None:
        volume = scanner.acquire()
    elif isinstance(scanner, _AcquiresPatterns):
        volume = scanner.acquire_pattern(pattern)
    else:  # the loop asks for a pattern only of a scanner that lists patterns
        raise ValueError(f"the scanner {scanner.name!r} takes no scan pattern ({pattern.name})")
    acquire_s = time.perf_counter() - t0
    T_base_platform = np.asarray(hexapod.T_base_platform(), dtype=np.float64)
    return Acquisition(
        volume=volume,
        T_base_platform=T_base_platform,
        hint=platform_plane_hint(T_oct_base_estimate, T_base_platform),
        acquire_s=acquire_s,
    )


def observe(
    *,
    scanner: OctScanner,
    hexapod: Hexapod,
    T_oct_base_estimate: npt.ArrayLike,
    estimator: Estimates,
    pattern: ScanPreset | None = None,
    previous: npt.ArrayLike | None = None,
    predicted: npt.ArrayLike | None = None,
) -> Observation:
    """Acquire a C-scan now (``acquire``) and estimate the sample's pose in it, warm-started
    from ``previous`` (the last accepted ``T_oct_sample``, if any) and ``predicted`` (it
    moved by the step commanded since, if any). Raises the devices' DeviceError and the
    estimator's ValueError."""
    acq = acquire(
        scanner=scanner, hexapod=hexapod, T_oct_base_estimate=T_oct_base_estimate, pattern=pattern
    )
    estimate = estimator.estimate(
        acq.volume,
        platform_plane_hint=acq.hint,
        previous_T_oct_sample=previous,
        predicted_T_oct_sample=predicted,
    )
    return Observation(acquisition=acq, estimate=estimate)
