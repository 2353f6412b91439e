"""The ``fast`` plan's verdict from scans held at rest (``FastParams.hold_to_verify``): near
the goal the platform stays still while up to ``max_held`` scans on the reference's pattern
are taken; their mean within the tolerance, over ``n_verify`` of them at least, converges,
and after ``max_held`` without it the step follows their mean feature error (one step for
several scans' noise, not one scan's)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from server.devices.presets import ScanPreset
from server.geometry.transforms import FloatArray
from server.servo.fast_params import FastParams

__all__ = ["HeldScans"]


class HeldScans:
    """The scans since the platform last moved, and the step they end with."""

    def __init__(self, *, params: FastParams, tol: tuple[float, float]) -> None:
        self.params = params
        self.tol = tol
        self._scans: list[tuple[FloatArray, FloatArray]] = []
        """(pose error, feature error) of the scans since the platform last moved."""
        self.step: FloatArray | None = None
        """The mean feature error the step after the last scan follows where that scan ended
        a hold (None: its own)."""

    def clear(self) -> None:
        """The platform moves, or a coarse scan broke the series: no scan held."""
        self._scans.clear()

    def judge(
        self,
        e: FloatArray,
        e_feature: FloatArray,
        *,
        norm: float,
        pattern: ScanPreset,
        norms: Callable[[FloatArray], tuple[float, float, float]],
    ) -> tuple[str | None, bool]:
        """This scan (its pose and feature errors, its ``norm`` in tolerances) added to the
        held ones: why their mean converged (None: not yet), and whether to hold the platform
        still for the next scan. ``norms``: the plan's (|t| mm, |θu| deg, in tolerances)."""
        if norm > self.params.hold_within:
            self._scans.clear()  # far: step by this scan at once
            return None, False
        self._scans.append((e, e_feature))
        t_mm, r_deg, mean_norm = norms(np.mean([h[0] for h in self._scans], axis=0))
        n = len(self._scans)
        if n >= self.params.n_verify and mean_norm <= 1.0:
            return (
                f"the mean of {n} scans on the reference's pattern ({pattern.name}) with the "
                f"platform at rest within {self.tol[0] * 1000:g} µm and {self.tol[1]:g}° "
                f"({t_mm * 1000:.1f} µm, {r_deg:.3f}°; each within "
                f"{self.params.hold_within:g}x the tolerance)"
            ), False
        if n >= self.params.max_held:
            self.step = np.mean([h[1] for h in self._scans], axis=0)
            self._scans.clear()
            return None, False
        return None, True
