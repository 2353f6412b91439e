"""Flat interfaces spanning the field (issue 21, point 2): a coverslip or a liquid surface
over the sample, a glass dish's bottom under it. Each is specular and bright, and where it
lies over the sample it is every A-scan's first return: the surface step would take the whole
field for the sample.

Found on the first-return depth map: a plane (RANSAC on ~3000 A-scans, then total least
squares of its inliers) on which at least ``MIN_SHARE`` of the grid's A-scans lie within
``TOLERANCE_MM``. With nothing above it (under ``MAX_ABOVE`` of the A-scans) it is a
**cover**: the A-scans on it are detected again beneath it, and a second face parallel to it
within ``PLATE_MAX_MM`` beneath makes it a glass plate (a coverslip, n 1.52), else one face
over the sample is a liquid surface (n 1.33). With the sample above it it is a **floor**
(a dish's bottom): the platform the segmentation removes, where it lies above the platform's
predicted plane by more than the plane search's reach (nearer, the platform's own fit finds it).
A plane on the platform's predicted plane is the platform, never a cover.

Refraction: OCT measures the optical path; a depth d below an interface appears at n·d
(group index, ~1.34 for water and 1.5 for glass at 1300 nm; 1.33 and 1.52 taken). Beneath a
liquid surface at z_i a point seen at z lies at z_i + (z − z_i)/n; beneath a glass plate
whose faces are t_opt apart as seen (t = t_opt / n of glass), every point lies (n − 1)·t
higher than seen: (n − 1)/n · t_opt. The depths are corrected along the beam, not flagged:
uncorrected, the pose would carry the interface (88 µm beneath a 0.17 mm coverslip; under
water a z-stretch of 1.33 about the surface, a tilt wherever the sample is), and it would
change with the liquid's level. Not corrected: the lateral shift of a ray refracted by a
tilted interface (water tilted by 1°: 4 µm per mm of depth below it; a coverslip: < 1 µm).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from server.estimation.artefacts import Interface, InterfaceKind
from server.estimation.fast import moments as moments_fast
from server.estimation.fast import near_plane as near_plane_fast
from server.estimation.fast import plane as plane_fast
from server.estimation.implementation import segmentation_is_fast
from server.estimation.platform_plane import Plane
from server.estimation.surface import SurfaceMap

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "MIN_SHARE",
    "N_GLASS",
    "N_WATER",
    "PlaneFit",
    "beneath",
    "centre_depth_mm",
    "corrected_depths",
    "dominant_plane",
    "find_plane",
    "near_plane",
    "plane_depth_mm",
    "points_at",
    "tilt_deg",
]

#: Group indices assumed (at ~1300 nm).
N_WATER = 1.33
N_GLASS = 1.52
#: An interface holds at least this share of the A-scans that give a return or were
#: rejected as saturated (a face facing the beam streaks its own) as first returns,
MIN_SHARE = 0.7
#: and at least this share of the grid's A-scans.
MIN_SEEN = 0.3
#: A cover has at most this share of the A-scans above it (a floor has the sample there).
MAX_ABOVE = 0.02
#: Its A-scans lie this close to the plane (it is specular and flat: ~1 µm of depth noise).
TOLERANCE_MM = 0.015
#: A glass plate's second face lies at most this far (as seen) beneath its first.
PLATE_MAX_MM = 1.0
#: Parallel faces: their normals within this angle.
PARALLEL_DEG = 1.0
#: A-scans beneath a face are searched from this far below it (its PSF's tail, a margin).
BENEATH_MM = 0.02
#: The RANSAC's subsample and hypotheses.
_SAMPLE = 3000
_HYPOTHESES = 64


@dataclasses.dataclass(frozen=True)
class PlaneFit:
    """A plane in the depth map and how the A-scans lie about it."""

    plane: Plane
    share: float
    """A-scans on it, of those with a return or rejected as saturated."""
    above: float
    """A-scans above it (nearer the scanner) by more than 3 tolerances, of the same."""

    def depth_at_centre_mm(self, surface: SurfaceMap) -> float:
        return centre_depth_mm(self.plane, surface)

    @property
    def tilt_deg(self) -> float:
        return tilt_deg(self.plane)

    def interface(
        self,
        surface: SurfaceMap,
        kind: InterfaceKind,
        *,
        refractive_index: float | None = None,
        thickness_mm: float | None = None,
        corrected: bool = False,
    ) -> Interface:
        """The report of this plane as an interface of ``kind``."""
        return Interface(
            kind=kind,
            depth_mm=self.depth_at_centre_mm(surface),
            tilt_deg=self.tilt_deg,
            share=self.share,
            refractive_index=refractive_index,
            thickness_mm=thickness_mm,
            corrected=corrected,
            normal=(
                float(self.plane.normal[0]),
                float(self.plane.normal[1]),
                float(self.plane.normal[2]),
            ),
        )


def centre_depth_mm(plane: Plane, surface: SurfaceMap) -> float:
    """The plane's depth under the field's centre."""
    x, y = surface.xy_mm()
    return float(plane_depth_mm(plane, x.mean(), y.mean()))


def tilt_deg(plane: Plane) -> float:
    """The plane's tilt from facing the beam (deg)."""
    return math.degrees(math.acos(min(1.0, abs(float(plane.normal[2])))))


def plane_depth_mm(plane: Plane, x_mm: npt.ArrayLike, y_mm: npt.ArrayLike) -> FloatArray:
    """The plane's depth (oct z) at lateral positions."""
    n, p = plane.normal, plane.point_mm
    x, y = np.asarray(x_mm, dtype=np.float64), np.asarray(y_mm, dtype=np.float64)
    return p[2] - (n[0] * (x - p[0]) + n[1] * (y - p[1])) / n[2]


def find_plane(
    surface: SurfaceMap, *, seed: int = 0, below_mm: FloatArray | None = None
) -> PlaneFit | None:
    """The plane that most of the grid's first returns lie on (None: none holds
    ``MIN_SHARE``); ``below_mm``: (nx, ny) only returns deeper than this count."""
    nx, ny = surface.shape
    n_grid = nx * ny
    valid = surface.valid
    if below_mm is not None:
        valid = valid & (surface.depth_mm > below_mm)
    idx = np.flatnonzero(valid)
    # The A-scans that give a point: a face facing the beam saturates and streaks its own
    # (rejected, no point: half the field under a coverslip tilted by 0.7°, the simulator).
    n_seen = (
        max(len(idx) + int(np.count_nonzero(surface.rejected)), 1)
        if (surface.rejected is not None)
        else n_grid
    )
    n_seen = min(n_seen, n_grid)
    if len(idx) < MIN_SHARE * n_seen or len(idx) < MIN_SEEN * n_grid:
        return None
    rng = np.random.default_rng(seed)
    pick = idx[rng.choice(len(idx), size=min(_SAMPLE, len(idx)), replace=False)]
    P = points_at(surface, pick)
    plane = dominant_plane(P, rng, hypotheses=_HYPOTHESES)
    if plane is None:
        return None
    hh = plane.height(P)  # the subsample's shares, scaled to the grid's A-scans
    share = float(np.count_nonzero(np.abs(hh) <= TOLERANCE_MM)) / len(pick) * len(idx) / n_seen
    above = float(np.count_nonzero(hh > 3 * TOLERANCE_MM)) / len(pick) * len(idx) / n_seen
    if share < MIN_SHARE:
        return None
    return PlaneFit(plane=plane, share=share, above=above)


def dominant_plane(
    P: FloatArray, rng: np.random.Generator, *, hypotheses: int, plain: bool = False
) -> Plane | None:
    """The plane most of ``P`` lies on within ``TOLERANCE_MM`` (RANSAC on ``hypotheses``
    triples, then the total least squares of its inliers). ``plain``: the hypotheses' counts
    from numpy's (n, h) matrix of heights (the oracle) instead of the numba kernel
    (``fast.plane.inlier_counts``: one pass, no BLAS threads; the matrix product took 2 to
    20 ms for 8 192 points on a shared 2-core machine, the kernel ~0.3 ms)."""
    if len(P) < 3:
        return None
    tri = P[rng.integers(0, len(P), size=(hypotheses, 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(nrm, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        return None
    tri, nrm = tri[ok], nrm[ok] / norm[ok, None]
    offset = np.einsum("hk,hk->h", nrm, tri[:, 0])
    if plain or not plane_fast.available:
        h = P @ nrm.T - offset
        best = int(np.argmax((np.abs(h) <= TOLERANCE_MM).sum(axis=0)))
        h_best = h[:, best]
    else:
        best = int(np.argmax(plane_fast.inlier_counts(P, nrm, offset, TOLERANCE_MM)))
        n0, n1, n2 = nrm[best]  # elementwise: no BLAS threads for one column either
        h_best = P[:, 0] * n0 + P[:, 1] * n1 + P[:, 2] * n2 - offset[best]
    # ``compress``: the rows ``P[mask]`` gives, without its element-wise walk (8x slower).
    inl = np.compress(np.abs(h_best) <= TOLERANCE_MM, P, axis=0)
    if len(inl) < 3:
        return None
    c = inl.mean(axis=0) if plain else moments_fast.mean_rows(inl)  # the same floats
    return Plane.oriented(c, np.linalg.eigh((inl - c).T @ (inl - c))[1][:, 0])


def points_at(surface: SurfaceMap, flat_index: npt.NDArray[np.intp]) -> FloatArray:
    """(n, 3) the surface's points at the A-scans ``flat_index`` (oct frame, mm)."""
    x, y = surface.xy_mm()
    i, j = np.divmod(flat_index, surface.shape[1])
    return np.column_stack([x[i], y[j], surface.depth_mm.reshape(-1)[flat_index]])


def depth_map(surface: SurfaceMap, plane: Plane) -> FloatArray:
    """(nx, ny) the plane's depth at each A-scan."""
    x, y = surface.xy_mm()
    return plane_depth_mm(plane, x[:, None], y[None, :])


def near_plane(
    surface: SurfaceMap, plane: Plane, half_mm: float, *, plain: bool | None = None
) -> npt.NDArray[np.intp]:
    """The A-scans (flat indices, ascending) whose first return lies within ``half_mm`` of
    ``plane``'s depth. ``plain``: through the depth map and a mask (the oracle) instead of
    the kernel's one pass (``fast.near_plane``: the same indices); default: the
    segmentation's switch (``implementation``)."""
    if plain is None:
        plain = not segmentation_is_fast()
    if plain:
        zp = depth_map(surface, plane)
        return np.flatnonzero(surface.valid & (np.abs(surface.depth_mm - zp) <= half_mm))
    x, y = surface.xy_mm()
    return near_plane_fast.near(
        surface.depth_mm, surface.k_index, x, y, plane.point_mm, plane.normal, half_mm
    )


def beneath(surface: SurfaceMap, fit: PlaneFit) -> tuple[npt.NDArray[np.intp], FloatArray]:
    """The A-scans (flat indices) whose first return lies on the plane, and the depth map of
    where to search beneath it (the plane plus ``BENEATH_MM``)."""
    zp = depth_map(surface, fit.plane)
    on = surface.valid & (np.abs(surface.depth_mm - zp) <= 3 * TOLERANCE_MM)
    return np.flatnonzero(on), zp + BENEATH_MM


def corrected_depths(
    surface: SurfaceMap,
    *,
    kind: str,
    first: Plane,
    second: Plane | None = None,
) -> SurfaceMap:
    """The depths beneath a cover corrected for its refraction (module docstring): beneath a
    liquid surface ``first``, scaled by 1/n about it; beneath a glass plate's faces ``first``
    and ``second``, moved up by (n − 1)/n of the faces' distance as seen."""
    depth = surface.depth_mm.copy()
    z1 = depth_map(surface, first)
    if kind == "liquid":
        below = surface.valid & (depth > z1 + TOLERANCE_MM)
        depth[below] = z1[below] + (depth[below] - z1[below]) / N_WATER
    elif second is not None:
        z2 = depth_map(surface, second)
        below = surface.valid & (depth > z2 + TOLERANCE_MM)
        depth[below] -= (N_GLASS - 1.0) / N_GLASS * (z2[below] - z1[below])
    return dataclasses.replace(surface, depth_mm=depth)


def parallel(a: Plane, b: Plane) -> bool:
    """The planes' normals within ``PARALLEL_DEG``."""
    cos = abs(float(np.dot(a.normal, b.normal)))
    return math.degrees(math.acos(min(1.0, cos))) <= PARALLEL_DEG
