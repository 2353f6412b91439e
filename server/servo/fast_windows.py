"""The windows of the reference's grid a ``fast`` plan scans near the goal
(``strategy.FastPlan``; the scanner takes regions, ``interfaces.takes_regions``): a window
around where the last cloud lies, along x with a strip of plate beside it, worth taking only
where it is a small share of the full scan's A-scans; one whose cloud touched its border is
cut, and after ``max_window_cuts`` the run takes none again."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.devices.presets import RegionPattern, ScanPreset, grid_window, window_of
from server.servo.fast_params import FastParams

__all__ = ["Windows", "ascans"]


def ascans(pattern: ScanPreset) -> int:
    """A-scans of a pattern's grid: what its acquisition time is made of."""
    return pattern.shape[0] * pattern.shape[1]


class Windows:
    """One run's windows of the reference's grid: where the next goes, and how many were cut."""

    def __init__(self, *, reference_pattern: ScanPreset, params: FastParams, enabled: bool) -> None:
        self.reference_pattern = reference_pattern
        self.params = params
        self.enabled = enabled
        """The run takes windows (the scanner does, the settings allow, not too many cut)."""
        self.cuts = 0
        self.next: RegionPattern | None = None
        """The window around the last cloud (None: none worth it, or the last one cut it)."""

    def see(self, points_mm: npt.ArrayLike) -> None:
        """The cloud of the last accepted estimate (oct frame): where the next window goes."""
        if not self.enabled:
            return
        P = np.asarray(points_mm, dtype=np.float64)
        if len(P) == 0:
            self.next = None
            return
        m = self.params.region_margin_mm  # the plate's strip along the B-scans (x) beside it
        margin = np.array([m + self.params.region_plate_margin_mm, m])
        lo, hi = P[:, :2].min(axis=0) - margin, P[:, :2].max(axis=0) + margin
        w = grid_window(self.reference_pattern, lo_mm=(lo[0], lo[1]), hi_mm=(hi[0], hi[1]))
        worth = ascans(w) <= self.params.region_max_share * ascans(self.reference_pattern)
        self.next = w if worth else None

    def is_window(self, pattern: ScanPreset | None) -> bool:
        """Whether ``pattern`` is a window of the reference's grid (not the grid itself)."""
        return (
            isinstance(pattern, RegionPattern)
            and window_of(pattern, self.reference_pattern) is not None
        )

    def cut(self, *, for_good: bool = False) -> None:
        """The last window's cloud touched its border: no window until a cloud places the
        next; after ``max_window_cuts`` none again in the run (at once ``for_good``: a window
        that cannot read what the run needs, ``judge.layer_unread``)."""
        self.next = None
        self.cuts += 1
        self.enabled = self.enabled and self.cuts < self.params.max_window_cuts and not for_good
