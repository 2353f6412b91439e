"""Scale-aware, trimmed refinement after the rigid ICP (issue 9): tissue that shrank, lost
parts or lost a surface layer since its reference.

A rigid fit of a shrunk sample cannot match both its ends: its robust kernel locks onto one
and the centroid slides (3 % over a 3 mm fly is ~20 µm along the long axis). Here the
current cloud is fitted to the reference by a *similarity* ``x_ref = s R x + t``, point to
plane, by Gauss-Newton on the 7 parameters (rotation, translation, and a scale about the
matched points' centroid), with its correspondences trimmed to those within 3 robust sigmas
of the fit (overlap-adaptive: a cut part, a cut face or a new bump has no true match and
goes, whatever its share) and Tukey weights within them. The scale is reported as a size
change (negative: shrunk); its fixed point is the centroid of the *matched* material (the
scale is about the material seen, never a slide of the whole). ``icp_size.with_scale`` then
scales the current cloud by it about that centroid and runs its finest rigid scale again.

The scale is fitted only where the view can tell it (``min_scale_sensitivity_mm`` and the
two after it): measured on the simulator's half preset, a unit scale moves the fly's and the
ant's points by 0.14-0.19 mm rms after the best rigid compensation, the branch's (a bent
cylinder with steep ends) by 0.05 mm, the test blob's by 0.18 mm.

A lost or gained surface layer (erosion, a surface that dried) is an 8th parameter beside
the scale: a uniform offset of the surface along its normals, ``x_ref = s R x + t`` with
``n . (x_ref - q) + offset = 0``. A rigid or similarity fit takes the eroded outline for a
tilt (the fly eroded by 10 µm: 0.25° and 0.23° in the noise-free top view); with the offset,
0.03°, and the offset reads the layer's depth. It is fitted only where the view tells it
from a shift along the beam and from the scale (``min_offset_sensitivity``,
``min_scale_beside_offset_mm``): on a cylinder an offset is a radial scale.

Also: the share of the reference surface the current cloud covers after the fit (a cut
sample leaves part of it unmatched), the basis of the estimate's ``changed`` flag.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from server.estimation.fast import icp_scale as icp_scale_fast
from server.estimation.fast import nearest
from server.estimation.fast import scale_loops as loops
from server.estimation.fast.nearest import CellIndex
from server.estimation.scale_fit import Equations, ScaleFitParams, Sensitivity
from server.geometry.transforms import FloatArray, make_T


@dataclasses.dataclass(frozen=True)
class ScaleFit:
    """The similarity fit of the current cloud onto the reference."""

    T_ref_cur: FloatArray
    """4x4 rigid: the similarity's rotation, placed by the matched material's centroid."""
    T_similarity: FloatArray
    """4x4 ``[[s R, t], [0, 1]]``: the similarity itself (current → reference)."""
    scale: float
    """s of ``x_ref = s R x + t``: reference size over current size."""
    overlap_fraction: float
    """Share of the current points kept by the trimming (matched in the reference)."""
    rmse_mm: float
    """RMS point-to-plane residual of the kept correspondences."""
    iterations: int
    scale_observable: bool = True
    """False: the view cannot tell a size change (``min_scale_sensitivity_mm``); s = 1."""
    scale_sensitivity_mm: float = math.nan
    """RMS normal displacement of a unit scale change after the best rigid compensation."""
    offset_mm: float = 0.0
    """The current surface lies this far beneath the reference's, along its normals (mm;
    > 0: a layer lost, < 0: one gained); 0 where not observable."""
    offset_observable: bool = False
    """False: the view cannot tell an offset from a shift (``min_offset_sensitivity``)."""
    offset_std_mm: float = math.nan
    """The offset's standard error: the kept residuals' rms through the last iteration's
    normal equations (NaN where not fitted)."""
    matched_centroid_mm: FloatArray = dataclasses.field(default_factory=lambda: np.zeros(3))
    """(3,) the centroid of the matched current points (oct frame, now): the scale's fixed
    point, whose image places the rigid pose."""

    @property
    def scale_change_pct(self) -> float:
        """The current sample's size change against the reference, % (negative: shrunk)."""
        return (1.0 / self.scale - 1.0) * 100.0


def fit_similarity(
    target_points_mm: npt.ArrayLike,
    target_normals: npt.ArrayLike,
    target_tree: cKDTree | CellIndex,
    source_points_mm: npt.ArrayLike,
    *,
    T_init: npt.ArrayLike,
    params: ScaleFitParams | None = None,
    fast: bool = True,
) -> ScaleFit:
    """Trimmed point-to-plane similarity fit of ``source_points_mm`` (current, oct frame)
    onto the target (reference points, their unit normals and KD-tree, or its ``CellIndex``:
    the same matches), from the rigid ``T_init`` (current → reference). ``fast``: each
    iteration's equations in one numba pass (``icp_scale_fast``; the same fit to rounding),
    else numpy's (its oracle)."""
    p = params or ScaleFitParams()
    Q = np.asarray(target_points_mm, dtype=np.float64)
    N = np.asarray(target_normals, dtype=np.float64)
    X = np.asarray(source_points_mm, dtype=np.float64)
    if len(X) > p.max_points:
        X = X[:: math.ceil(len(X) / p.max_points)]
    T0 = np.asarray(T_init, dtype=np.float64)
    fit = _Fit(R=T0[:3, :3].copy(), t=T0[:3, 3].copy())
    dist = p.start_distance_mm
    equations = icp_scale_fast.equations if fast and icp_scale_fast.available else _equations
    for it in range(1, p.max_iterations + 1):
        fit.iterations = it
        Y = X @ (fit.s * fit.R).T + fit.t
        d, j = target_tree.query(Y, k=1, distance_upper_bound=dist)
        eq = equations(Y, d, j, Q, N, first=it == 1, offset=fit.offset, params=p)
        if eq is None:
            break  # fewer than 10 matches
        if eq.sensitivity is not None:  # what the view can tell, decided once (untrimmed)
            fit.choose_parameters(eq.sensitivity, p)
        fit.kept, fit.rmse, fit.last = eq.kept, eq.rmse, eq
        delta = _gauss_newton_step(eq, fit.cols)
        if delta is None:
            break  # fewer than 10 kept, or singular equations
        fit.move(delta, centre=eq.c)
        dist = max(p.final_distance_mm, dist * 0.7)
        if _settled(delta) and dist <= p.final_distance_mm:
            break
        if it == 1 and fast and isinstance(target_tree, CellIndex) and loops.available:
            _rest_in_one(fit, X, Q, N, target_tree, dist=dist, p=p)
            break
    return _result(fit, X, T0, p)


def _rest_in_one(
    fit: _Fit,
    X: FloatArray,
    Q: FloatArray,
    N: FloatArray,
    index: CellIndex,
    *,
    dist: float,
    p: ScaleFitParams,
) -> None:
    """``fit_similarity``'s iterations after the first in one numba call
    (``fast.scale_loops``; the loop above is its oracle, to rounding)."""
    if p.max_iterations < 2:
        return
    count = p.max_iterations - 1
    bounds = loops.bounds_from(dist, final_mm=p.final_distance_mm, count=count + 1)
    R, t, s, offset, it, reached, kept, rmse, A, has_A = loops.similarity(
        np.ascontiguousarray(X), Q, N, loops.pack(index, bounds), fit.R, fit.t, float(fit.s),
        float(fit.offset), np.asarray(fit.cols, np.int64), 2, p.max_iterations,
        float(p.final_distance_mm), float(p.trim_sigmas), float(p.min_sigma_mm),
    )  # fmt: skip
    fit.R, fit.t, fit.s, fit.offset, fit.iterations = R, t, float(s), float(offset), int(it)
    if reached:
        fit.kept, fit.rmse = kept, float(rmse)
        fit.last = Equations(
            kept, float(rmse), A if has_A else None, np.zeros(8), np.zeros(3), None
        )


@dataclasses.dataclass
class _Fit:
    """The Gauss-Newton iteration's state: the similarity ``x_ref = s R x + t`` and the
    surface offset so far, and what the last iteration kept."""

    R: FloatArray
    t: FloatArray
    s: float = 1.0
    offset: float = 0.0
    cols: list[int] = dataclasses.field(default_factory=lambda: list(range(6)))
    """The parameters fitted: rotation, translation, [scale (6)], [offset (7)]."""
    sensitivity: Sensitivity | None = None
    """What the view can tell (from the first iteration's untrimmed matches)."""
    kept: npt.NDArray[np.intp] = dataclasses.field(default_factory=lambda: np.zeros(0, np.intp))
    """The last iteration's trimmed correspondences (indices of the source points)."""
    rmse: float = math.nan
    iterations: int = 0
    last: Equations | None = None
    """The last iteration's equations that reached the trimming: the offset's standard error
    is theirs (``_offset_std``, once at the end: the parameters fitted are chosen in the
    first iteration, so each iteration's would be the same function of its own)."""

    def choose_parameters(self, sensitivity: Sensitivity, p: ScaleFitParams) -> None:
        """The scale, and the offset beside it, where the view can tell them."""
        self.sensitivity = sensitivity
        if sensitivity.scale_observable(p):
            self.cols.append(6)
            if p.fit_offset and (
                sensitivity.scale_beside_offset_mm >= p.min_scale_beside_offset_mm
                and sensitivity.offset >= p.min_offset_sensitivity
            ):
                self.cols.append(7)

    def move(self, delta: FloatArray, *, centre: FloatArray) -> None:
        """Apply a step (rotation vector, translation, scale change about ``centre``, offset)."""
        omega, v, ds = delta[:3], delta[3:6], float(delta[6])
        R_w = rotation_of(omega)
        self.t = centre + (1.0 + ds) * (R_w @ (self.t - centre)) + v
        self.R, self.s = R_w @ self.R, self.s * (1.0 + ds)
        self.offset = self.offset + float(delta[7])


def _gauss_newton_step(eq: Equations, cols: list[int]) -> FloatArray | None:
    """The step of all eight parameters (0 for those not fitted) from the normal equations
    restricted to ``cols``; None: fewer than 10 kept, or the equations singular."""
    if eq.A is None:
        return None
    A, b = eq.A[np.ix_(cols, cols)], eq.b[cols]
    delta = np.zeros(8)
    try:
        delta[cols] = np.linalg.solve(A + 1e-12 * np.eye(len(cols)), b)
    except np.linalg.LinAlgError:
        return None
    return delta


def _settled(delta: FloatArray) -> bool:
    """A step too small to matter (rotation, translation, scale, offset)."""
    return bool(
        np.linalg.norm(delta[:3]) < 1e-6
        and np.linalg.norm(delta[3:6]) < 1e-5
        and abs(float(delta[6])) < 1e-6
        and abs(delta[7]) < 1e-6
    )


def _result(fit: _Fit, X: FloatArray, T0: FloatArray, p: ScaleFitParams) -> ScaleFit:
    """The fit as reported: its rigid part placed by the matched material; the start (s = 1,
    not observable) where nothing was kept or the scale or offset ran beyond their bounds."""
    sensitivity = math.nan if fit.sensitivity is None else fit.sensitivity.scale_mm
    keep = np.zeros(len(X), bool)
    keep[fit.kept] = True
    s, R, t, offset = fit.s, fit.R, fit.t, fit.offset
    if not keep.any() or abs(s - 1.0) > p.max_scale_change or abs(offset) > p.start_distance_mm:
        share = float(keep.mean()) if len(X) else 0.0
        return ScaleFit(
            T0.copy(), T0.copy(), 1.0, share, fit.rmse, fit.iterations, False, sensitivity
        )
    # The rigid part, placed by the matched material: its centroid maps where the similarity
    # maps it, so a shrinkage about it moves neither it nor the pose.
    c_cur = X[keep].mean(axis=0)
    c_ref = s * (R @ c_cur) + t
    return ScaleFit(
        T_ref_cur=make_T(R, c_ref - R @ c_cur),
        T_similarity=make_T(s * R, t),
        scale=s,
        overlap_fraction=float(keep.mean()),
        rmse_mm=fit.rmse,
        iterations=fit.iterations,
        scale_observable=6 in fit.cols,
        scale_sensitivity_mm=sensitivity,
        matched_centroid_mm=c_cur,
        offset_mm=offset,
        offset_observable=7 in fit.cols,
        offset_std_mm=(
            _offset_std(fit.last, fit.cols) if 7 in fit.cols and fit.last is not None else math.nan
        ),
    )


def _offset_std(eq: Equations, cols: list[int]) -> float:
    """The offset's standard error, rmse·√(A⁻¹)₇₇ over the fitted parameters (NaN where it
    is not fitted or the equations are singular): measured at the half preset, ``rig``, a
    standing core's (told mostly by its steep walls) 2.2-3.0 µm, the eroded fly's 1.4-1.8."""
    if eq.A is None or 7 not in cols or not math.isfinite(eq.rmse):
        return math.nan
    try:
        inv = np.linalg.inv(eq.A[np.ix_(cols, cols)])
    except np.linalg.LinAlgError:
        return math.nan
    k = cols.index(7)
    return float(eq.rmse * math.sqrt(max(float(inv[k, k]), 0.0)))


def _jacobian(y: FloatArray, n: FloatArray, c: FloatArray) -> FloatArray:
    """(m, 8) rows [u x n, n, u . n, 1] of the residual n . (y - q) + offset, u = y - c."""
    u = y - c
    J = np.empty((len(y), 8))
    J[:, 0:3] = np.cross(u, n)
    J[:, 3:6] = n
    J[:, 6] = np.einsum("ij,ij->i", u, n)
    J[:, 7] = 1.0
    return J


def _equations(
    Y: FloatArray,
    d: FloatArray,
    j: npt.NDArray[np.intp],
    Q: FloatArray,
    N: FloatArray,
    *,
    first: bool,
    offset: float,
    params: ScaleFitParams,
) -> Equations | None:
    """The iteration's equations from the moved source ``Y`` and its nearest target points
    (``d``, ``j``: ``query``'s) in numpy, ``icp_scale_fast``'s oracle; None: fewer than 10
    matches. ``first``: the view's sensitivities too."""
    p = params
    near = np.flatnonzero(np.isfinite(d))
    if len(near) < 10:
        return None
    jn = j[near]
    y, n = Y[near], N[jn]
    r = np.einsum("ij,ij->i", y - Q[jn], n) + offset
    sensitivity = None
    if first:
        J0 = _jacobian(y, n, y.mean(axis=0))
        sensitivity = Sensitivity.of(J0.T @ J0, len(J0))
    abs_r = np.abs(r)
    sigma = max(1.4826 * float(np.median(abs_r)), p.min_sigma_mm)
    ok = np.flatnonzero(abs_r <= p.trim_sigmas * sigma)
    kept = near[ok]
    y, n, r = y[ok], n[ok], r[ok]
    rmse = float(np.sqrt(np.mean(r**2))) if len(r) else math.nan
    if len(r) < 10:
        return Equations(kept, rmse, None, np.zeros(0), np.zeros(3), sensitivity)
    w = (1.0 - (r / (p.trim_sigmas * sigma)) ** 2) ** 2  # Tukey within the trim
    c = (w @ y) / w.sum()
    Jm = _jacobian(y, n, c)
    Jw = Jm.T * w
    return Equations(kept, rmse, Jw @ Jm, -(Jw @ r), c, sensitivity)


def matched_fraction(
    reference_points_mm: npt.ArrayLike,
    fitted_current_points_mm: npt.ArrayLike,
    *,
    match_distance_mm: float,
) -> float:
    """Share of the reference points that have a (fitted) current point within
    ``match_distance_mm``: the part of the reference surface found again."""
    ref = np.asarray(reference_points_mm, dtype=np.float64)
    cur = np.asarray(fitted_current_points_mm, dtype=np.float64)
    if len(ref) == 0 or len(cur) == 0:
        return 0.0
    # A cell grid is built and queried in half the time of a KD-tree (``nearest``): the
    # same points within the distance.
    index = (
        CellIndex(cur, match_distance_mm / 2.0, columns=True) if nearest.available else cKDTree(cur)
    )
    d, _ = index.query(ref, k=1, distance_upper_bound=match_distance_mm)
    return float(np.mean(np.isfinite(d)))


def rotation_of(omega: FloatArray) -> FloatArray:
    """Rotation matrix of the rotation vector ``omega`` (rad), Rodrigues."""
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.eye(3)
    k = omega / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
