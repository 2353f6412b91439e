"""Scan presets: the paper's grid, coarser ones over the same field of view, and regions of
interest (``RegionPattern``): a grid over part of the field, or a wider one."""

from __future__ import annotations

import dataclasses
import math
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
        (nx, ny, nz), (sx, sy, sz) = self.shape, self.voxel_size_um
        return nx * sx / 1000.0, ny * sy / 1000.0, nz * sz / 1000.0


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


@dataclasses.dataclass(frozen=True)
class RegionPattern(ScanPreset):
    """A grid over a region of interest, or a field wider than the configured one: ``shape``
    x ``voxel_size_um`` wide, its first voxel corner at ``origin_mm`` (x, y) in the oct frame
    (the configured grid's own first corner is the origin). A scanner that takes one says so
    (``interfaces.takes_regions``) and how far it may reach."""

    origin_mm: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def over(
        cls,
        *,
        name: str,
        origin_mm: tuple[float, float],
        size_mm: tuple[float, float],
        ascans: tuple[int, int],
        like: ScanPreset,
    ) -> RegionPattern:
        """``ascans`` (nx, ny) over ``size_mm`` (x, y) from ``origin_mm``, with ``like``'s
        depth sampling."""
        (sx, sy), (nx, ny) = size_mm, ascans
        if not (nx >= 1 and ny >= 1 and sx > 0 and sy > 0):
            raise ValueError(f"a region has a positive size and A-scans, got {size_mm}, {ascans}")
        nz, dz = like.shape[2], like.voxel_size_um[2]
        return cls(
            name, (nx, ny, nz), (sx * 1000.0 / nx, sy * 1000.0 / ny, dz), origin_mm=origin_mm
        )


def grid_window(
    preset: ScanPreset, *, lo_mm: tuple[float, float], hi_mm: tuple[float, float]
) -> RegionPattern:
    """The part of ``preset``'s own grid (its A-scans, at their very positions) that covers
    the x, y box ``lo_mm``..``hi_mm``, clipped to the field; named ``"<preset>@i0,j0"``. The
    A-scans are the configured grid's so that a region's cloud samples the surface where the
    reference's did: an offset of a fraction of the pitch changes the estimate as much as new
    noise does."""
    nx, ny, _ = preset.shape
    dx, dy, _ = (v / 1000.0 for v in preset.voxel_size_um)
    eps = 1e-9  # a bound on a node (2.6 mm / 0.02 mm = 130.00000000000003) is that node
    i0 = min(max(math.floor(lo_mm[0] / dx + eps), 0), nx - 1)
    j0 = min(max(math.floor(lo_mm[1] / dy + eps), 0), ny - 1)
    i1 = max(min(math.ceil(hi_mm[0] / dx - eps), nx), i0 + 1)
    j1 = max(min(math.ceil(hi_mm[1] / dy - eps), ny), j0 + 1)
    return RegionPattern(
        f"{preset.name}@{i0},{j0}",
        (i1 - i0, j1 - j0, preset.shape[2]),
        preset.voxel_size_um,
        origin_mm=(i0 * dx, j0 * dy),
    )


def window_of(pattern: ScanPreset, preset: ScanPreset) -> tuple[int, int] | None:
    """``pattern``'s first A-scan (i0, j0) on ``preset``'s grid when it is a window of that
    grid (the same pitch and depth sampling, its origin on a grid node, inside the field);
    None when it is not."""
    if not isinstance(pattern, RegionPattern):
        return (0, 0) if pattern == preset else None
    pitches = zip(pattern.voxel_size_um, preset.voxel_size_um, strict=True)
    if pattern.shape[2] != preset.shape[2] or not all(
        math.isclose(a, b, rel_tol=1e-9) for a, b in pitches
    ):
        return None
    ij = []
    for a in (0, 1):
        k = pattern.origin_mm[a] * 1000.0 / preset.voxel_size_um[a]
        if (
            abs(k - round(k)) > 1e-6
            or round(k) < 0
            or round(k) + pattern.shape[a] > preset.shape[a]
        ):
            return None
        ij.append(round(k))
    return ij[0], ij[1]
