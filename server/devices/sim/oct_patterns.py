"""The simulated scanner's coarser grids and windows of its own grid (``PatternScanner``):
``oct.SimulatedOct``'s ``patterns`` and ``acquire_pattern``. Each pattern gets a child scanner
of its grid in the parent's session (its noise floor, brightness, drift: the same seed; its
own noise draws), the parent's motion and artefacts; a window's A-scans are the parent's own,
with their own PSF sub-rays (so a still sample shows the same speckle in both)."""

from __future__ import annotations

import threading

from server.devices.interfaces import AcquisitionKind, Volume
from server.devices.lifecycle import Lifecycle
from server.devices.presets import ScanPreset, lateral_pattern, window_of
from server.devices.sim.artefacts import Artefacts
from server.devices.sim.motion import ScanMotion
from server.devices.sim.raycast import RayGrid
from server.devices.sim.rig_scan import RigScan

__all__ = ["PatternScanning"]


class PatternScanning:
    """``SimulatedOct``'s patterns (a mixin: the scanner's state is its own)."""

    _preset: ScanPreset
    _lock: threading.Lock
    _life: Lifecycle
    _grid: RayGrid
    _rig: RigScan | None
    _patterns: dict[str, PatternScanning]
    """Its children by pattern (``SimulatedOct``s: what ``set_motion`` and
    ``set_artefacts`` pass on to)."""

    def acquire(self) -> Volume:
        raise NotImplementedError

    def set_motion(self, motion: ScanMotion) -> None:
        raise NotImplementedError

    def set_artefacts(self, artefacts: Artefacts) -> None:
        raise NotImplementedError

    def _acquire_locked(self) -> Volume:
        raise NotImplementedError

    def _new_child(self, grid: ScanPreset, *, kind: AcquisitionKind) -> PatternScanning:
        """A scanner of ``grid`` in this one's session (``acquire_pattern``'s)."""
        raise NotImplementedError

    @property
    def patterns(self) -> tuple[ScanPreset, ...]:
        """Its own grid and the same field of view with 2x and 4x fewer A-scans per axis (the
        spectrometer's depth sampling stays: a real scanner's line rate does not depend on
        the lateral grid, so only the A-scan count sets the time)."""
        return (self._preset, *(lateral_pattern(self._preset, k) for k in (2, 4)))

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        """One C-scan on a coarser grid, or on a window of its own (a ``RegionPattern`` from
        ``presets.grid_window``): the same scene, the same rig clock (advanced by that grid's
        acquisition time), the same session (noise floor, brightness, drift: the same seed),
        its own noise draws. A window's A-scans are the grid's own, with their own PSF (so a
        still sample shows the same speckle in both)."""
        if pattern == self._preset:
            return self.acquire()
        window = window_of(pattern, self._preset)
        if window is None and pattern not in self.patterns:
            names = ", ".join(p.name for p in self.patterns)
            raise ValueError(
                f"this scanner takes the patterns {names} or a window of {self._preset.name} "
                f"(presets.grid_window), not {pattern.name!r}"
            )
        key = pattern.name if window is None else f"window {pattern.shape[0]}x{pattern.shape[1]}"
        with self._lock:
            child = self._patterns.get(key)
            if child is None:
                grid = (
                    pattern
                    if window is None
                    else ScanPreset(key, pattern.shape, pattern.voxel_size_um)
                )
                child = self._new_child(grid, kind="coarse" if window is None else "window")
                self._patterns[key] = child
        with self._life.activity():
            if window is None:
                return child.acquire()
            return child._acquire_window(window, self._rig)

    def _acquire_window(self, window: tuple[int, int], parent: RigScan | None) -> Volume:
        """One C-scan of this grid placed at A-scan ``window`` of its parent's, whose sub-rays'
        PSF offsets (``parent``'s, the whole grid's) it takes."""
        nx, ny, _ = self._preset.shape
        i0, j0 = window
        with self._lock, self._life.activity():
            self._grid.place(window)
            if self._rig is not None and parent is not None:
                cut = parent.offsets_mm[:, i0 : i0 + nx, j0 : j0 + ny]
                self._rig.use_offsets(cut, reach_mm=parent.reach_mm)
            return self._acquire_locked()
