"""A marked site (issue 23): the disc of the reference a repositioning must bring back best,
and the registration weighted to it.

A deformed, shrunk or cut sample has no rigid pose that lays all of it on its reference; the
pathologist cares about one site. ``refine_at_site`` refines the pipeline's registration
(current → reference) by point-to-plane least squares whose correspondences are weighted by
a smooth kernel of the reference point's lateral distance ρ to the site's centre, in the
reference (``oct`` frame then):

    w(ρ) = exp(−ρ² / (2 σ²)) + w_floor,   σ = max(``sigma_radii`` · radius,
                                              ``min_sigma_pitches`` · the scan's pitch),

with the floor ``w_floor`` such that all the matches together weigh ``floor_share`` of what the
kernel gives them (a share, not a per-point weight: a small site among 50 times as many points
elsewhere would otherwise be outvoted by them), so that the site's material decides the pose
while the rest still pins down what the site alone cannot (a flat site's lateral shifts and
its turn about z). Measured on synthetic clouds of a bumpy surface bent in depth by 20 µm rms,
a 0.4 mm site: a per-point floor of 0.02 let the far points pull the site 28 µm sideways;
this share of 0.1 brings it to the floor. It
runs on the current cloud as seen (not the scale fit's corrected one): a shrinkage about the
sample's centroid moves an off-centre site, and the site's own pose is what is wanted.

Pure: numpy arrays and the ``ReferenceModel`` in, a 4x4 out.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.estimation.icp import ReferenceModel
from server.estimation.uncertainty import points_rms_std_mm, pose_covariance
from server.geometry.transforms import FloatArray, apply_T, make_T

#: The robust kernel's scale at least (mm). Measured at the half preset: 15 µm kept the shrunk
#: fly's 0.75 mm site within 0.4 µm of its floor where 30 µm left it 4.6 µm and 50 µm 8.6 µm
#: off it (the far points a shrink moves 20-45 µm then pulled), the deformed fly unchanged.
_TUKEY_MIN_K_MM = 0.015
#: A site's radius bounds (mm): a few A-scans of the paper's 20 µm pitch at least, at most a
#: quarter of its 8 mm field (a site is a part of the sample, not most of it).
MIN_SITE_RADIUS_MM = 0.05
MAX_SITE_RADIUS_MM = 2.0


@dataclasses.dataclass(frozen=True)
class SiteRegion:
    """A disc in the reference's ``oct`` frame (every depth beneath it)."""

    center_mm: tuple[float, float]
    """x, y of its centre in the scanner frame at the reference, mm."""
    radius_mm: float
    """Its lateral radius, mm."""
    weighted: bool = True
    """Weight the registration to it (False: only report its estimated TRE)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.center_mm[0]) and math.isfinite(self.center_mm[1])):
            raise ValueError("a site's centre must be finite")
        if not MIN_SITE_RADIUS_MM <= self.radius_mm <= MAX_SITE_RADIUS_MM:
            raise ValueError(
                f"a site's radius must be {MIN_SITE_RADIUS_MM:g}-{MAX_SITE_RADIUS_MM:g} mm, "
                f"not {self.radius_mm:g}"
            )

    def lateral_mm(self, points_mm: npt.ArrayLike) -> FloatArray:
        """(n,) each point's lateral (x, y) distance to the centre, mm."""
        P = np.asarray(points_mm, dtype=np.float64)
        return np.asarray(np.hypot(P[:, 0] - self.center_mm[0], P[:, 1] - self.center_mm[1]))

    def inside(self, points_mm: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(n,) which points lie within the disc (laterally)."""
        return self.lateral_mm(points_mm) <= self.radius_mm


@dataclasses.dataclass(frozen=True)
class SiteParams:
    """How the registration is weighted to a site."""

    sigma_radii: float = 1.0
    """The kernel's σ in site radii (1: the disc's rim weighs 0.61) …"""
    min_sigma_pitches: float = 10.0
    """… and at least this many of the scan's lateral pitches: a small site on a coarse grid
    holds too few A-scans to pin itself down. Measured on the deformed fly's 0.25 mm site at
    the half preset (40 µm, σ = 6 pitches), sample put back 10-30 µm off along y: its
    estimate slid 7-17 µm along the site's ridge, 1-7 µm at σ = 0.4 mm (10 pitches); at the
    full preset's 20 µm (12.5 pitches) and for the 0.5 mm sites nothing changes."""
    floor_share: float = 0.1
    """What all the matches weigh at the floor, as a share of the kernel's total weight."""
    max_distance_mm: float = 0.08
    """Correspondences farther than this (the finest ICP scale's) are left out."""
    iterations: int = 20
    """Gauss-Newton steps at most …"""
    step_mm: float = 1e-5
    """… stopping once one moves the site by less than this (mm) …"""
    step_rad: float = 1e-6
    """… and turns by less than this (rad)."""
    site_radii: float = 1.5
    """Current points within this many σ of the site (laterally) are thinned to
    ``max_site_points``, those within ``near_radii`` σ to ``max_near_points``, the rest to
    ``max_far_points``, each weighted by its thinning (a C-scan's cloud is far denser than the
    pose needs, but the site's own points are what pins it down)."""
    max_site_points: int = 12000
    near_radii: float = 4.0
    max_near_points: int = 4000
    max_far_points: int = 2500

    def sigma_mm(self, site: SiteRegion, pitch_mm: float) -> float:
        """The kernel's σ (mm) for ``site`` on a scan of lateral pitch ``pitch_mm``."""
        return max(self.sigma_radii * site.radius_mm, self.min_sigma_pitches * pitch_mm)

    def kernel(
        self, site: SiteRegion, reference_points_mm: FloatArray, pitch_mm: float = 0.0
    ) -> FloatArray:
        """(n,) the kernel's weight of each reference point (1 at the centre), no floor."""
        rho = site.lateral_mm(reference_points_mm)
        return np.asarray(np.exp(-0.5 * (rho / self.sigma_mm(site, pitch_mm)) ** 2))

    def with_floor(self, kernel: FloatArray, multiplicity: FloatArray) -> FloatArray:
        """(n,) the matches' weights: ``kernel`` plus the floor (``floor_share``)."""
        total = float(np.sum(kernel * multiplicity))
        return kernel + self.floor_share * total / max(float(np.sum(multiplicity)), 1.0)


@dataclasses.dataclass(frozen=True)
class SiteFit:
    """The registration weighted to a site."""

    T_ref_cur: FloatArray
    """4x4 current → reference."""
    iterations: int
    n_site_matches: int
    """Matched current points whose reference point lies within the disc."""
    tre_std_um: float | None
    """The fit's predicted rms error of the site's reference points (µm), from its weighted
    covariance (``uncertainty``); None where the fit is ill-posed."""


def _sources(
    site: SiteRegion,
    points_mm: FloatArray,
    T_ref_cur: FloatArray,
    params: SiteParams,
    pitch_mm: float,
) -> tuple[FloatArray, FloatArray]:
    """(points, multiplicity): every current point near the site, the rest thinned."""
    X = apply_T(T_ref_cur, points_mm)
    rho = site.lateral_mm(X) / params.sigma_mm(site, pitch_mm)
    tiers = (
        (rho <= params.site_radii, params.max_site_points),
        ((rho > params.site_radii) & (rho <= params.near_radii), params.max_near_points),
        (rho > params.near_radii, params.max_far_points),
    )
    parts = []
    for which, most in tiers:
        idx = np.flatnonzero(which)
        stride = max(1, math.ceil(len(idx) / most))
        parts.append((idx[::stride], float(stride)))
    P = np.concatenate([points_mm[idx] for idx, _ in parts])
    m = np.concatenate([np.full(len(idx), stride) for idx, stride in parts])
    return P, m


def refine_at_site(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    T_ref_cur: npt.ArrayLike,
    site: SiteRegion,
    params: SiteParams = SiteParams(),
    pitch_mm: float = 0.0,
) -> SiteFit:
    """The registration ``T_ref_cur`` (current → reference) refined with the correspondences
    weighted to ``site`` (see the module's docstring), onto the reference's finest ICP target
    (its points and normals, steep faces left out); ``pitch_mm``: the current scan's lateral
    pitch (``SiteParams.min_sigma_pitches``)."""
    T = np.asarray(T_ref_cur, dtype=np.float64).copy()
    P, mult = _sources(site, np.asarray(points_mm, dtype=np.float64), T, params, pitch_mm)
    Q = np.asarray(reference.cloud.points)
    N = np.asarray(reference.cloud.normals)
    kq = params.kernel(site, Q, pitch_mm)
    tree = reference.fine_tree
    done = 0
    last: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None
    while done < params.iterations:
        done += 1
        X = apply_T(T, P)
        d, j = tree.query(X, k=1, distance_upper_bound=params.max_distance_mm)
        ok = np.isfinite(d)
        if np.count_nonzero(ok) < 12:
            break
        Xo, q, n = X[ok], Q[j[ok]], N[j[ok]]
        r = np.einsum("ij,ij->i", Xo - q, n)
        w_site = params.with_floor(kq[j[ok]], mult[ok])
        w = w_site * mult[ok] * _tukey(r, w_site * mult[ok])
        c = np.array([*site.center_mm, float(np.average(q[:, 2], weights=w))])
        J = np.hstack([n, np.cross(Xo - c, n)])
        H = (J * w[:, None]).T @ J
        try:
            delta = np.linalg.solve(H + 1e-12 * np.eye(6), -(J * w[:, None]).T @ r)
        except np.linalg.LinAlgError:
            break
        R = Rotation.from_rotvec(delta[3:]).as_matrix()
        T = make_T(R, c + delta[:3] - R @ c) @ T
        last = (Xo, q, n, w_site)
        if (
            np.linalg.norm(delta[:3]) < params.step_mm
            and np.linalg.norm(delta[3:]) < params.step_rad
        ):
            break
    n_site, tre = 0, None
    if last is not None:
        Xo, q, n, w_site = last
        n_site = int(np.count_nonzero(site.inside(q)))
        tre = site_tre_std_um(reference, site, Xo, q, n, weights=w_site)
    return SiteFit(T_ref_cur=T, iterations=done, n_site_matches=n_site, tre_std_um=tre)


def site_tre_at(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    T_ref_cur: npt.ArrayLike,
    site: SiteRegion,
    params: SiteParams = SiteParams(),
    pitch_mm: float = 0.0,
) -> float | None:
    """The predicted rms error (µm) at the site of an unweighted registration ``T_ref_cur``
    (``site_tre_std_um`` of its matches, equally weighted)."""
    T = np.asarray(T_ref_cur, dtype=np.float64)
    P, _ = _sources(site, np.asarray(points_mm, dtype=np.float64), T, params, pitch_mm)
    X = apply_T(T, P)
    d, j = reference.fine_tree.query(X, k=1, distance_upper_bound=params.max_distance_mm)
    ok = np.isfinite(d)
    Q, N = np.asarray(reference.cloud.points), np.asarray(reference.cloud.normals)
    return site_tre_std_um(reference, site, X[ok], Q[j[ok]], N[j[ok]])


def _tukey(r: FloatArray, w: FloatArray) -> FloatArray:
    """Tukey's biweight of the residuals about their weighted median, k = 4.685 weighted
    robust sigmas, at least ``_TUKEY_MIN_K_MM``: a part the fit does not explain (a cut face,
    a fold, tissue that moved elsewhere) weighs nothing. Weighted, about the site's median:
    at the start the site is off by what the plain fit left there (10-20 µm on a deformed
    sample), which a scale and centre set by the well-fitted rest cut off, leaving the site
    out of its own fit (the synthetic bent surface's site then slid 28 µm sideways)."""
    m = _weighted_median(r, w)
    sigma = 1.4826 * _weighted_median(np.abs(r - m), w)
    k = max(4.685 * sigma, _TUKEY_MIN_K_MM)
    u = np.clip((r - m) / k, -1.0, 1.0)
    return np.asarray((1.0 - u**2) ** 2)


def _weighted_median(x: FloatArray, w: FloatArray) -> float:
    order = np.argsort(x)
    c = np.cumsum(w[order])
    return float(x[order][np.searchsorted(c, 0.5 * c[-1])])


def site_points(reference: ReferenceModel, site: SiteRegion) -> FloatArray:
    """The reference cloud's points within the site (oct frame then)."""
    return reference.points_mm[site.inside(reference.points_mm)]


def site_tre_std_um(
    reference: ReferenceModel,
    site: SiteRegion,
    X: FloatArray,
    q: FloatArray,
    normals: FloatArray,
    *,
    weights: FloatArray | None = None,
) -> float | None:
    """The predicted rms error (µm) at the site's reference points of a registration that
    laid ``X`` on ``q`` (reference frame), with ``weights`` as it weighted them: the pose
    covariance (``uncertainty.pose_covariance``) carried to each point. It says how well the
    matches pin the site down, not how far the tissue moved non-rigidly there."""
    targets = site_points(reference, site)
    if len(targets) == 0:
        return None
    origin = np.array([*site.center_mm, float(np.mean(targets[:, 2]))])
    cov = pose_covariance(X, q, normals, origin=origin, weights=weights)
    if cov is None:
        return None
    return 1000.0 * points_rms_std_mm(cov, targets, origin=origin)
