"""Scan presets: the paper's grid and coarser ones over the same field of view."""

from __future__ import annotations

import dataclasses
from typing import Literal

PresetName = Literal["full", "half", "quarter"]


@dataclasses.dataclass(frozen=True)
class ScanPreset:
    """A C-scan grid. Every preset covers the paper's 8 x 9 x 3.54 mm field of view."""

    name: str
    shape: tuple[int, int, int]
    """(nx, ny, nz) voxels."""
    voxel_size_um: tuple[float, float, float]
    """Voxel pitch (x, y, z) in µm."""

    @property
    def fov_mm(self) -> tuple[float, float, float]:
        return tuple(n * s / 1000.0 for n, s in zip(self.shape, self.voxel_size_um, strict=True))  # type: ignore[return-value]


PRESETS: dict[str, ScanPreset] = {
    # Paper III-D: 400 x 450 x 1024 voxels of 20 x 20 x 3.46 µm.
    "full": ScanPreset("full", (400, 450, 1024), (20.0, 20.0, 3.46)),
    "half": ScanPreset("half", (200, 225, 512), (40.0, 40.0, 6.92)),
    "quarter": ScanPreset("quarter", (100, 113, 256), (80.0, 9000.0 / 113, 13.84)),
}


def get_preset(name: str) -> ScanPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def lateral_pattern(preset: ScanPreset, factor: int) -> ScanPreset:
    """``preset``'s field of view with ``factor`` times fewer A-scans along x and y (rounded),
    the same depth sampling; named ``"<preset>/<factor>"``: the coarser patterns a scanner
    offers the fast strategy (the simulator's and the Thorlabs adapter's alike)."""
    nx, ny, nz = preset.shape
    fov = preset.fov_mm
    mx, my = max(1, round(nx / factor)), max(1, round(ny / factor))
    return ScanPreset(
        f"{preset.name}/{factor}",
        (mx, my, nz),
        (fov[0] * 1000.0 / mx, fov[1] * 1000.0 / my, preset.voxel_size_um[2]),
    )
