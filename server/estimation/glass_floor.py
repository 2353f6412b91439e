"""A glass floor the platform carries (a glass-bottom dish, a slide) that its own reflection
does not give away (issue 21): tilted by more than ~2° its faces no longer send the beam back,
and what shows of it is a weak diffuse return from its top face in part of the A-scans and,
elsewhere, the platform seen through the glass, n·t deeper (0.26 mm beneath a 0.17 mm dish
bottom, as seen). Neither holds the ``interfaces.MIN_SHARE`` of the field that ``find_plane``
asks of an interface, and the platform's fit then takes the platform seen through the glass:
the glass top's returns, 0.26 mm above it, pass for the sample (the artefacts set's branch on
a dish matched its reference at 40 %) and the platform reads 88 µm deeper than it is (an
unseen cover's sign, ``platform_shift``).

Found here as two parallel planes near the platform's predicted plane, ``GAP_MM`` apart, the
upper one (the glass top) reaching the field's borders (a flat-topped sample on the platform
is an island in it). The top one is the floor the segmentation removes the sample from, as
for a dish seen (``defences``). Not found: a glass thicker than ``GAP_MM`` allows (a 1 mm slide).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation import interfaces
from server.estimation.artefacts import Interface
from server.estimation.fast import moments as moments_fast
from server.estimation.fast import near_plane as near_plane_fast
from server.estimation.fast import profile as profile_fast
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap

__all__ = ["GAP_MM", "Floor", "above", "find_floor", "glass_above"]

#: The glass's faces as seen (n·t): a #1 coverslip's 0.13 mm to a 0.4 mm plate.
GAP_MM = (0.15, 0.6)
#: The band about the predicted plane searched (its error, ~0.2-0.3 mm, and the gap).
SEARCH_MM = 0.9
#: Each plane holds at least this share of the grid's A-scans (the branch's dish at 16°:
#: its top face in 8 %, the platform beneath in 48 %, the tape beneath in 20 %),
MIN_SHARE = 0.04
#: and the top one spreads over this share of the field along x or y.
MIN_EXTENT = 0.3
#: A glass top too weak for the threshold: its peak in the mean A-scan above the plate, dB
#: (residual fixed-pattern lines: up to 3 dB, ``RigRealism.fpn_db``).
PEAK_DB = 4.0
_SAMPLE = 3000
_HYPOTHESES = 48


@dataclasses.dataclass(frozen=True)
class Floor:
    """A glass floor: its top face and what is seen beneath it."""

    top: Plane
    beneath: Plane
    top_share: float
    """The share of the grid's A-scans on the top face."""

    def interface(self, surface: SurfaceMap) -> Interface:
        """Its report (a dish's: the floor the sample rests on)."""
        return Interface(
            kind="dish",
            depth_mm=interfaces.centre_depth_mm(self.top, surface),
            tilt_deg=interfaces.tilt_deg(self.top),
            share=self.top_share,
        )


def find_floor(surface: SurfaceMap, hint: Plane, *, seed: int = 0) -> Floor | None:
    """The glass floor near the predicted platform ``hint`` (None: none; module docstring):
    the plane most returns near it lie on, and a second one parallel to it ``GAP_MM`` away
    (not the tape's 60 µm); the upper of the two must reach the field's border (a glass
    spans it: a flat-topped sample on the platform is an island in it)."""
    nx, ny = surface.shape
    idx = interfaces.near_plane(surface, hint, SEARCH_MM)
    if len(idx) < 2 * MIN_SHARE * nx * ny:
        return None
    rng = np.random.default_rng(seed)
    pick = idx[rng.choice(len(idx), size=min(_SAMPLE, len(idx)), replace=False)]
    P = interfaces.points_at(surface, pick)
    scale = len(idx) / len(pick) / (nx * ny)  # a subsample point's share of the grid
    first = interfaces.dominant_plane(P, rng, hypotheses=_HYPOTHESES)
    if first is None:
        return None
    h = first.height(P)
    off = np.abs(h) >= GAP_MM[0] - interfaces.TOLERANCE_MM
    # The glass top may be a small part of what lies off the first plane (the sample's
    # returns near the platform): more hypotheses for it.
    enough = np.count_nonzero(off) * scale >= MIN_SHARE
    rest = np.compress(off, P, axis=0)  # = P[off], faster
    second = interfaces.dominant_plane(rest, rng, hypotheses=4 * _HYPOTHESES) if enough else None
    if second is None or not interfaces.parallel(first, second):
        return None
    c = moments_fast.mean_rows(P)  # P.mean(axis=0)'s floats
    da, db = (float(interfaces.plane_depth_mm(p, c[0], c[1])) for p in (first, second))
    if not GAP_MM[0] <= abs(da - db) <= GAP_MM[1]:
        return None
    top, beneath = (first, second) if da < db else (second, first)
    on_top = np.abs(top.height(P)) <= interfaces.TOLERANCE_MM
    on_beneath = np.abs(beneath.height(P)) <= interfaces.TOLERANCE_MM
    if min(np.count_nonzero(on_top), np.count_nonzero(on_beneath)) * scale < MIN_SHARE:
        return None
    if not _reaches_border(pick[on_top], surface):
        return None
    return Floor(top=top, beneath=beneath, top_share=float(np.count_nonzero(on_top)) * scale)


def above(surface: SurfaceMap, floor: Plane) -> SurfaceMap:
    """``surface`` without the returns beneath a glass ``floor`` (the platform and its tape
    seen through the glass: nothing of a sample resting on it), so that the platform's fit
    refines the floor, not what lies beneath it."""
    beneath = surface.valid & (
        surface.depth_mm > interfaces.depth_map(surface, floor) + 3 * interfaces.TOLERANCE_MM
    )
    if not beneath.any():
        return surface
    k = np.where(beneath, -1, surface.k_index).astype(surface.k_index.dtype)
    depth = np.where(beneath, np.nan, surface.depth_mm)
    return dataclasses.replace(surface, k_index=k, depth_mm=depth)


def _reaches_border(flat_index: npt.NDArray[np.intp], surface: SurfaceMap) -> bool:
    """A-scans that reach two of the field's borders and spread over ``MIN_EXTENT`` of it
    along x or y (a glass's part that shows: a band where it comes nearer the focus)."""
    nx, ny = surface.shape
    if len(flat_index) < 10:
        return False
    i, j = np.divmod(flat_index, ny)
    edge_i, edge_j = max(1, nx // 50), max(1, ny // 50)
    sides = (i.min() < edge_i, i.max() >= nx - edge_i, j.min() < edge_j, j.max() >= ny - edge_j)
    spread = max(np.ptp(i) / nx, np.ptp(j) / ny)
    return sum(sides) >= 2 and spread >= MIN_EXTENT


def profile_above(
    data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    surface: SurfaceMap,
    plate: Plane,
    *,
    max_ascans: int = 3000,
    plain: bool = False,
) -> npt.NDArray[np.float64] | None:
    """The mean A-scan above the plate, over the A-scans whose first return lies on it
    (counts; index o: o samples above the plate's sample), out to ``GAP_MM[1]``; None with
    too few such A-scans. A glass top too weak for any one A-scan's threshold shows in it.
    ``plain``: the A-scans' filter and numpy's gather (the oracle) instead of the kernels
    (``fast.near_plane`` with the windows' reach, ``fast.profile``)."""
    dz_mm = surface.voxel_size_um[2] / 1000.0
    reach = math.ceil(GAP_MM[1] / dz_mm) + 1
    plain = plain or not profile_fast.available
    if plain:
        idx = interfaces.near_plane(surface, plate, interfaces.TOLERANCE_MM)
        k = surface.k_index.reshape(-1)[idx]
        idx = idx[k - reach >= surface.first_sample]
    else:  # the windows' reach tested in the same pass (the same A-scans)
        x, y = surface.xy_mm()
        idx = near_plane_fast.near(
            surface.depth_mm,
            surface.k_index,
            x,
            y,
            plate.point_mm,
            plate.normal,
            interfaces.TOLERANCE_MM,
            min_k=surface.first_sample + reach,
        )
    if len(idx) < 100:
        return None
    idx = idx[:: max(1, len(idx) // max_ascans)]
    k = surface.k_index.reshape(-1)[idx]
    flat: npt.NDArray[np.integer[Any]] = np.ascontiguousarray(data).reshape(-1)  # type: ignore[assignment]  # numpy's stub loses the dtype in reshape
    starts = idx.astype(np.intp) * data.shape[2] + k
    if plain:
        at = starts[:, None] - np.arange(reach)[None, :]
        return np.asarray(flat[at], np.float64).mean(axis=0)
    # Summed where the samples lie (the plain gather copied whole A-scans first: 9 ms on the
    # full grid, now ~0.5); integers, which the float64 mean of the same samples sums
    # exactly: the same profile to the bit.
    return profile_fast.window_sums(flat, starts, reach) / float(len(idx))


def glass_above(
    data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    surface: SurfaceMap,
    plate: Plane,
    *,
    db_count: float | None,
    line_depths_mm: tuple[float, ...] = (),
) -> Interface | None:
    """A glass top over the plate that no A-scan's threshold catches (None: none), as a
    dish's report (its share: none of the A-scans' first returns): a peak of ``PEAK_DB`` in
    the mean A-scan above the plate (``profile_above``) within ``GAP_MM``, not at a fixed
    line's depth. Measured at the half
    grid: +7.5 dB at 0.25 mm above the plate under the soak's dish tilted by the hexapod,
    ±0.1 dB elsewhere, a weak coverslip's far above (≥ 1 mm)."""
    profile = profile_above(data, surface, plate)
    if profile is None or db_count is None:
        return None
    dz_mm = surface.voxel_size_um[2] / 1000.0
    lo = math.floor(GAP_MM[0] / dz_mm)
    base = float(np.median(profile[lo:]))
    o = lo + int(np.argmax(profile[lo:]))
    if (profile[o] - base) * db_count < PEAK_DB:
        return None
    at_mm = interfaces.centre_depth_mm(plate, surface) - o * dz_mm
    if any(abs(at_mm - d) <= 3 * dz_mm for d in line_depths_mm):
        return None  # a fixed line where the plate lies level
    return Interface(kind="dish", depth_mm=at_mm, tilt_deg=interfaces.tilt_deg(plate), share=0.0)
