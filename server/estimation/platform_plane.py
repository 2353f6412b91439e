"""The platform plane under the sample, in the depth map (SPEC §2.3, step 2 of the
segmentation): known approximately from the robot's pose (the hint: from the hand-eye estimate
and the hexapod's reported pose, off by ~1° and ~0.2 mm) and refined by an iteratively trimmed
total-least-squares fit of the points near it; or, without a hint, found by RANSAC when one
plane holds a large share of the points, spans the field of view and has nothing beyond it.

The grid work runs as kernels (``plane_fast``) under the segmentation's ``fast``
implementation, numpy under ``plain``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.estimation.fast import plane as plane_fast
from server.estimation.implementation import segmentation_is_fast
from server.geometry.transforms import FloatArray

BoolArray = npt.NDArray[np.bool_]


@dataclasses.dataclass(frozen=True)
class Plane:
    """A plane in the ``oct`` frame."""

    point_mm: FloatArray
    """(3,) a point on it."""
    normal: FloatArray
    """(3,) unit normal pointing to the scanner's side (negative oct z): "above"."""

    def height(self, points_mm: npt.ArrayLike) -> FloatArray:
        """Signed distance (mm) above the plane."""
        return (np.asarray(points_mm, dtype=np.float64) - self.point_mm) @ self.normal

    @staticmethod
    def oriented(point_mm: npt.ArrayLike, normal: npt.ArrayLike) -> Plane:
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        return Plane(np.asarray(point_mm, dtype=np.float64).copy(), -n if n[2] > 0 else n)


@dataclasses.dataclass(frozen=True)
class DepthGrid:
    """The depth map's points without building an (n, 3) array for all of them."""

    x_mm: FloatArray
    y_mm: FloatArray
    depth_mm: npt.NDArray[np.floating]

    def height(self, plane: Plane) -> FloatArray:
        """(nx, ny) signed height above ``plane``."""
        n, p = plane.normal, plane.point_mm
        hx = (self.x_mm - p[0]) * n[0]
        hy = (self.y_mm - p[1]) * n[1]
        if segmentation_is_fast():  # one pass instead of four (the same operations, bit for bit)
            return plane_fast.plane_height(self.depth_mm, hx, hy, p[2], n[2])
        return (self.depth_mm - p[2]) * n[2] + (hx[:, None] + hy[None, :])

    def points(self, flat_index: npt.NDArray[np.intp]) -> FloatArray:
        i, j = np.divmod(flat_index, len(self.y_mm))
        return np.column_stack([self.x_mm[i], self.y_mm[j], self.depth_mm.ravel()[flat_index]])

    def band(self, mask: BoolArray, plane: Plane, half_mm: float, max_points: int) -> FloatArray:
        """Points of ``mask`` within ``half_mm`` of ``plane``, regularly subsampled to at most
        ``max_points``."""
        if segmentation_is_fast():  # two passes over the grid instead of six and a full-grid index
            n, p = plane.normal, plane.point_mm
            return plane_fast.band_points(
                self.depth_mm,
                mask,
                (self.x_mm - p[0]) * n[0],
                (self.y_mm - p[1]) * n[1],
                p[2],
                n[2],
                half_mm=half_mm,
                max_points=max_points,
                x=self.x_mm,
                y=self.y_mm,
            )
        return self.sample(mask & (np.abs(self.height(plane)) <= half_mm), max_points)

    def sample(self, mask: BoolArray, max_points: int) -> FloatArray:
        """Points of ``mask``, regularly subsampled to at most ``max_points``."""
        idx = np.flatnonzero(mask)
        if len(idx) > max_points:  # a regular subsample is as good for 3 parameters
            idx = idx[:: len(idx) // max_points + 1]
        return self.points(idx)


def _tls_plane(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Total least-squares plane: centroid and the covariance's smallest eigenvector."""
    c = points.mean(axis=0)
    q = points - c
    _, vecs = np.linalg.eigh(q.T @ q)
    return c, vecs[:, 0]


def _trimmed_fit(
    P: FloatArray, plane: Plane, band_mm: float, min_points: int
) -> tuple[Plane, float] | None:
    """The TLS plane of the points within ``band_mm`` of ``plane`` and the robust sigma of
    their heights above it; None with fewer than ``min_points`` there."""
    # Fast: two passes over the points (numpy's axis-0 mean alone took 0.15 ms).
    if segmentation_is_fast():
        n, c, scatter = plane_fast.trimmed_plane(P, plane.point_mm, plane.normal, band_mm)
        if n < min_points:
            return None
        new = Plane.oriented(c, np.linalg.eigh(scatter)[1][:, 0])
        h = plane_fast.abs_heights(
            P, plane.point_mm, plane.normal, band_mm, new.point_mm, new.normal, n
        )
        return new, 1.4826 * float(np.median(h))
    sel = np.abs(plane.height(P)) <= band_mm
    if sel.sum() < min_points:
        return None
    c, normal = _tls_plane(P[sel])
    new = Plane.oriented(c, normal)
    return new, 1.4826 * float(np.median(np.abs(new.height(P[sel]))))


def refine_plane(
    grid: DepthGrid,
    mask: BoolArray,
    hint: Plane,
    *,
    search_mm: float,
    min_band_mm: float,
    iterations: int = 8,
    min_points: int = 30,
    max_fit_points: int = 8000,
) -> Plane:
    """The platform plane refined from the points (of ``mask``) near the hint: the band's
    median offset first (robust to the hint's ~0.2 mm: the platform dominates the band),
    then total least squares iteratively trimmed to 3 robust sigmas (no less than
    ``min_band_mm``). With too few points near it: the hint itself."""
    P = grid.band(mask, hint, search_mm, max_fit_points)
    if len(P) < min_points:
        return hint
    offset = float(np.median(hint.height(P)))
    plane = Plane(hint.point_mm + offset * hint.normal, hint.normal)
    band = search_mm / 2
    for _ in range(iterations):
        fit = _trimmed_fit(P, plane, band, min_points)
        if fit is None:
            break
        plane, sigma = fit
        new_band = max(3.0 * sigma, min_band_mm)
        if new_band >= band * 0.98:
            break
        band = new_band
    return plane


def fit_platform_plane(
    grid: DepthGrid,
    mask: BoolArray,
    *,
    tolerance_mm: float,
    min_fraction: float,
    max_beyond_fraction: float = 0.05,
    min_extent_fraction: float = 0.8,
    n_hypotheses: int = 128,
    n_sample: int = 2000,
    seed: int = 0,
) -> Plane | None:
    """Without a hint: the dominant plane by RANSAC on a subsample, accepted only if it holds
    ``min_fraction`` of the points, almost nothing lies beyond it (the holder is the deepest
    surface) and it spans ``min_extent_fraction`` of the field of view in x or y (the plate
    is larger than the field of view; a sample's flat top is an island in it), then refined."""
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(mask)
    S = grid.points(idx[rng.choice(len(idx), size=min(n_sample, len(idx)), replace=False)])
    tri = S[rng.integers(0, len(S), size=(n_hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return None
    tri, n = tri[ok], n[ok] / norm[ok, None]
    n[n[:, 2] > 0] *= -1  # towards the scanner
    r = S @ n.T - np.einsum("hk,hk->h", n, tri[:, 0])  # (points, hypotheses): heights
    is_in = np.abs(r) <= tolerance_mm
    inliers = is_in.sum(axis=0)
    beyond = (r < -3.0 * tolerance_mm).sum(axis=0)
    inliers[beyond > max_beyond_fraction * len(S)] = 0
    spans = np.zeros(len(inliers), bool)
    for axis, coords in ((0, grid.x_mm), (1, grid.y_mm)):
        fov = coords[-1] - coords[0]
        c = S[:, axis, None]
        extent = np.where(is_in, c, -np.inf).max(axis=0) - np.where(is_in, c, np.inf).min(axis=0)
        spans |= extent >= min_extent_fraction * fov
    inliers[~spans] = 0
    best = int(np.argmax(inliers))
    if inliers[best] < min_fraction * len(S):
        return None
    return refine_plane(
        grid,
        mask,
        Plane(tri[best, 0], n[best]),
        search_mm=3 * tolerance_mm,
        min_band_mm=tolerance_mm,
    )
