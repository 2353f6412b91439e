"""An anisotropic size change fitted where the view tells it (issue 24, point 3): tissue that
sagged on its mount (flattened along its normal), dried along one axis, or shrank and lost a
part at once.

The similarity fit (``icp_scale``) has one scale for all three axes: a sample flattened by 5 %
and shrunk by 3 % is not one, and a rigid or isotropic fit takes the flatter top for a tilt
(the fly cut, shrunk and flattened: 0.53° and 25 µm off at its reference pose, half preset,
``rig``). Here the scale is a diagonal ``D`` in the **reference's sample frame** (its PCA axes
``E``: e1 the long axis, e3 along the beam, into the sample), ``x_ref = E D Eᵀ (R x + t − c) +
c``, about the matched material's centroid ``c``: 10 parameters with the rotation, the
translation and the surface offset, by trimmed, Tukey-weighted Gauss-Newton point to plane
as the similarity fit.

Each axis's scale is fitted only where the view tells it: where a unit change of it, after
the rigid motion, the other axes and the offset have taken what they can (its Schur
complement in the unweighted normal equations, per point), still moves the points by
``min_axis_sensitivity_mm`` (rms along their normals). An axis the view cannot tell (a flat
slab's thickness: its top looks the same thicker, only deeper) is **held**: it follows the told ones
(a held lateral axis the other lateral one, the thickness the lateral ones: a shrinkage is
isotropic, a sag flattens along the beam alone) and is reported as such. A lone isotropic
scale where no single axis is told but their sum is (the similarity fit's rule), else none.

The rigid part is that of the matched material: its centroid maps where the affine fit maps
it. Where that material's centroid lies beneath the top is not seen; a scale along the beam
about the material's own centroid moves the top it shows by the scale change times that
depth, which no view from above tells from a move along the beam (reported in words:
``Anisotropy.held_words``).

A cut sample has its size fitted too, on the material that still matches: the cut face and
what lies beyond the reference's surface go by the trimming (3 robust sigmas, Tukey weights
within). A normal test is offered beside it (``source_normals``: a current point whose own
normal turns more than ``max_normal_deg`` from the reference's where it lands has no true
match); on the simulator's fly and slab cut by 20 % and shrunk by 3 % it changed the pose by
under 0.2 µm and 0.005°, so the pipeline (``icp_size.with_anisotropy``) spares its normals.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from server.estimation.fast import icp_aniso as aniso_fast
from server.estimation.fast import scale_loops as loops
from server.estimation.fast.nearest import CellIndex
from server.estimation.icp_aniso_told import PAIRS, STRAIN, choose_scales
from server.estimation.icp_scale import rotation_of
from server.estimation.scale_fit import ScaleFitParams
from server.geometry.transforms import FloatArray, make_T

AXIS_NAMES: tuple[str, str, str] = ("length (e1)", "width (e2)", "thickness (e3)")


@dataclasses.dataclass(frozen=True)
class Anisotropy:
    """The affine fit of the current cloud onto the reference."""

    T_ref_cur: FloatArray
    """4x4 rigid (current → reference): the matched material's motion."""
    T_affine: FloatArray
    """4x4 ``[[E D Eᵀ R, t], [0, 1]]``: the fit itself (current → reference)."""
    strain: FloatArray
    """(3, 3) S of the fit's ``L = S R`` (symmetric, reference's oct frame; identity: none)."""
    axis_scale: FloatArray
    """(3,) D: reference size over current size along the reference's e1, e2, e3."""
    axis_told: tuple[bool, bool, bool]
    """Per axis, whether the view told its scale (else held: ``icp_aniso_told``)."""
    scale_observable: bool
    """Any size fitted at all (an isotropic one at least)."""
    offset_mm: float
    """The current surface lies this far beneath the reference's along its normals."""
    offset_observable: bool
    overlap_fraction: float
    """Share of the current points kept by the trimming and the normal test."""
    rmse_mm: float
    iterations: int
    matched_centroid_mm: FloatArray
    """(3,) the matched current points' centroid (oct frame, now): the scale's fixed point."""
    axis_sensitivity_mm: FloatArray
    """(3,) RMS normal displacement of a unit scale of each axis after the rest took theirs."""

    @property
    def axis_change_pct(self) -> FloatArray:
        """(3,) the size change per axis, % (negative: shrunk)."""
        return (1.0 / self.axis_scale - 1.0) * 100.0

    @property
    def scale_change_pct(self) -> float:
        """The isotropic part: the change of the geometric mean size, %."""
        return float((np.prod(1.0 / self.axis_scale) ** (1.0 / 3.0) - 1.0) * 100.0)

    def held_words(self) -> str | None:
        """What the view cannot tell (None: every axis and the offset told, or no size
        fitted at all)."""
        held = [AXIS_NAMES[k] for k in range(3) if not self.axis_told[k]]
        if not self.scale_observable or (not held and self.offset_observable):
            return None
        if len(held) == 3:
            words = "the view tells the size only as a whole: no axis's change on its own"
        elif held:
            words = (
                f"the view cannot tell the {' or '.join(held)} change: taken as the change "
                "of the axes it tells"
            )
        else:
            words = "the view tells the size along every axis"
        if not self.offset_observable:  # a flat top: a layer lost looks like a move down
            words += ", nor a surface layer lost or gained from a move along the beam"
        return words


def fit_anisotropic(
    target_points_mm: npt.ArrayLike,
    target_normals: npt.ArrayLike,
    target_tree: cKDTree | CellIndex,
    source_points_mm: npt.ArrayLike,
    *,
    source_normals: npt.ArrayLike | None,
    axes: npt.ArrayLike,
    T_init: npt.ArrayLike,
    params: ScaleFitParams | None = None,
    fast: bool = True,
) -> Anisotropy:
    """Trimmed point-to-plane fit of ``source_points_mm`` (current, oct frame) onto the
    target (reference points, unit normals, index) by a rigid motion, a diagonal scale in
    ``axes`` (3x3, columns: the reference's sample axes, oct frame) and a surface offset,
    from the rigid ``T_init``. ``source_normals``: the current points' unit normals (the
    normal test; None: none). ``fast``: each iteration's equations in one numba pass
    (``aniso_fast``; the same fit to rounding; not with the normal test), else numpy's."""
    p = params or ScaleFitParams()
    Q = np.asarray(target_points_mm, dtype=np.float64)
    N = np.asarray(target_normals, dtype=np.float64)
    X = np.asarray(source_points_mm, dtype=np.float64)
    Ns = None if source_normals is None else np.asarray(source_normals, dtype=np.float64)
    if len(X) > p.max_points:
        step = math.ceil(len(X) / p.max_points)
        X, Ns = X[::step], None if Ns is None else Ns[::step]
    E = np.asarray(axes, dtype=np.float64)
    T0 = np.asarray(T_init, dtype=np.float64)
    L, t = T0[:3, :3].copy(), T0[:3, 3].copy()
    offset, dist = 0.0, p.start_distance_mm
    mix: FloatArray | None = None  # (k, 3): the fitted scale parameters' per-axis increments
    use_offset, told = False, (False, False, False)
    sens_axes, cols = np.zeros(3), np.eye(13)[:, :6]
    kept, rmse, iterations = np.zeros(0, np.intp), math.nan, 0
    one_pass = fast and Ns is None and aniso_fast.available
    for it in range(1, p.max_iterations + 1):
        iterations = it
        Y = X @ L.T + t
        d, j = target_tree.query(Y, k=1, distance_upper_bound=dist)
        if one_pass:
            eq = aniso_fast.equations(
                Y, d, j, Q, N, E, first=it == 1, offset=offset, trim_sigmas=p.trim_sigmas,
                min_sigma_mm=p.min_sigma_mm,
            )  # fmt: skip
        else:
            eq = _equations(Y, d, j, Q, N, E, first=it == 1, offset=offset, p=p, Ns=Ns, L=L)
        matches, kept_it, rmse_it, A, b, c, A0 = eq
        if matches < 10:
            break
        if A0 is not None:  # what the view can tell, decided once (untrimmed)
            mix, use_offset, told, sens_axes = choose_scales(A0, matches, p)
            cols = _projection(mix, use_offset)
        kept, rmse = kept_it, rmse_it
        if A is None:
            break
        try:
            solved = np.linalg.solve(cols.T @ A @ cols + 1e-12 * np.eye(cols.shape[1]), cols.T @ b)
        except np.linalg.LinAlgError:
            break
        delta: FloatArray = np.asarray(solved, dtype=np.float64)
        R_w = rotation_of(delta[:3])
        ds = np.zeros(6) if mix is None else delta[6 : 6 + len(mix)] @ mix
        M = np.eye(3) + _strain(ds, E)
        L = M @ R_w @ L
        t = c + M @ (R_w @ (t - c)) + delta[3:6]
        if use_offset:
            offset += float(delta[-1])
        dist = max(p.final_distance_mm, dist * 0.7)
        if _settled(delta) and dist <= p.final_distance_mm:
            break
        if it == 1 and one_pass and isinstance(target_tree, CellIndex) and loops.available:
            L, t, offset, iterations, got = _rest_in_one(
                X, Q, N, E, target_tree, L, t, offset=offset, cols=cols, mix=mix,
                use_offset=use_offset, dist=dist, p=p,
            )  # fmt: skip
            if got is not None:
                kept, rmse = got
            break
    return _result(
        X, T0, E, L, t, offset=offset, kept=kept, rmse=rmse, iterations=iterations, mix=mix,
        use_offset=use_offset, told=told, sens=sens_axes, p=p,
    )  # fmt: skip


def _rest_in_one(
    X: FloatArray,
    Q: FloatArray,
    N: FloatArray,
    E: FloatArray,
    index: CellIndex,
    L: FloatArray,
    t: FloatArray,
    *,
    offset: float,
    cols: FloatArray,
    mix: FloatArray | None,
    use_offset: bool,
    dist: float,
    p: ScaleFitParams,
) -> tuple[FloatArray, FloatArray, float, int, tuple[npt.NDArray[np.intp], float] | None]:
    """``fit_anisotropic``'s iterations after the first in one numba call
    (``fast.scale_loops``; its loop is the oracle, to rounding): (L, t, offset, iterations,
    the last kept and rmse, None where no iteration reached its equations)."""
    bounds = loops.bounds_from(dist, final_mm=p.final_distance_mm, count=p.max_iterations)
    mix_k = np.zeros((0, 6)) if mix is None else np.ascontiguousarray(mix, np.float64)
    L, t, offset, iterations, reached, kept, rmse = loops.anisotropic(
        np.ascontiguousarray(X), Q, N, np.ascontiguousarray(E), loops.pack(index, bounds),
        L, t, float(offset), np.ascontiguousarray(cols), mix_k, bool(use_offset), 2,
        p.max_iterations, float(p.final_distance_mm), float(p.trim_sigmas),
        float(p.min_sigma_mm),
    )  # fmt: skip
    got = (kept, float(rmse)) if reached else None
    return L, t, float(offset), int(iterations), got


_Equations = tuple[
    int, npt.NDArray[np.intp], float, FloatArray | None, FloatArray, FloatArray, FloatArray | None
]
"""An iteration's (matches, kept source indices, their rmse, A = Σ w J Jᵀ (13x13; None: fewer
than 10 kept), b = −Σ w J r, the weighted centroid, the untrimmed matches' JᵀJ about their
mean (the first iteration only: ``choose_scales``'s)), J ``_jacobian``'s rows."""


def _equations(
    Y: FloatArray,
    d: FloatArray,
    j: npt.NDArray[np.intp],
    Q: FloatArray,
    N: FloatArray,
    E: FloatArray,
    *,
    first: bool,
    offset: float,
    p: ScaleFitParams,
    Ns: FloatArray | None,
    L: FloatArray,
) -> _Equations:
    """An iteration's equations from the moved source ``Y`` and its nearest target points
    (``d``, ``j``) in numpy (``aniso_fast``'s oracle), with the normal test where ``Ns``."""
    near = np.flatnonzero(np.isfinite(d))
    if Ns is not None and len(near):  # the normal test: a cut face has no true match
        cos = np.abs(np.einsum("ij,ij->i", Ns[near] @ L.T, N[j[near]]))
        near = near[cos >= math.cos(math.radians(p.max_normal_deg))]
    none = np.zeros(0, np.intp)
    if len(near) < 10:
        return len(near), none, math.nan, None, np.zeros(13), np.zeros(3), None
    jn = j[near]
    y, n = Y[near], N[jn]
    r = np.einsum("ij,ij->i", y - Q[jn], n) + offset
    A0 = None
    if first:
        J0 = _jacobian(y, n, y.mean(axis=0), E)
        A0 = J0.T @ J0
    sigma = max(1.4826 * float(np.median(np.abs(r))), p.min_sigma_mm)
    ok = np.abs(r) <= p.trim_sigmas * sigma
    kept, y, n, r = near[ok], y[ok], n[ok], r[ok]
    rmse = float(np.sqrt(np.mean(r**2))) if len(r) else math.nan
    if len(r) < 10:
        return len(near), kept, rmse, None, np.zeros(13), np.zeros(3), A0
    w = (1.0 - (r / (p.trim_sigmas * sigma)) ** 2) ** 2
    c = (w @ y) / w.sum()
    J = _jacobian(y, n, c, E)
    Jw = J.T * w
    return len(near), kept, rmse, Jw @ J, -(Jw @ r), c, A0


def _projection(mix: FloatArray | None, use_offset: bool) -> FloatArray:
    """(13, k) the fitted parameters' columns in ``_jacobian``'s: rigid, the scale parameters
    (``mix``), the offset: the fitted Jacobian is ``_jacobian``'s times it."""
    T = np.zeros((13, 6 + (0 if mix is None else len(mix)) + int(use_offset)))
    T[:6, :6] = np.eye(6)
    if mix is not None:
        T[STRAIN, 6 : 6 + len(mix)] = mix.T
    if use_offset:
        T[9, -1] = 1.0
    return T


def _strain(ds: FloatArray, E: FloatArray) -> FloatArray:
    """The symmetric strain of increments ``ds`` (3 axes, 3 shears), oct frame."""
    S = np.diag(ds[:3])
    for k, (a, b) in enumerate(PAIRS):
        S[a, b] = S[b, a] = ds[3 + k]
    return E @ S @ E.T


def _jacobian(y: FloatArray, n: FloatArray, c: FloatArray, E: FloatArray) -> FloatArray:
    """(m, 13) rows [u x n, n, (n . e_k)(e_k . u) for k = 1..3, 1, the symmetric shears
    (n . e_i)(e_j . u) + (n . e_j)(e_i . u) for (i, j) in ``PAIRS``], u = y - c."""
    u = y - c
    ne, ue = n @ E, u @ E
    J = np.empty((len(y), 13))
    J[:, 0:3] = np.cross(u, n)
    J[:, 3:6] = n
    J[:, 6:9] = ne * ue
    J[:, 9] = 1.0
    for k, (a, b) in enumerate(PAIRS):
        J[:, 10 + k] = ne[:, a] * ue[:, b] + ne[:, b] * ue[:, a]
    return J


def _settled(delta: FloatArray) -> bool:
    return bool(
        np.linalg.norm(delta[:3]) < 1e-6
        and np.linalg.norm(delta[3:6]) < 1e-5
        and np.all(np.abs(delta[6:]) < 1e-6)
    )


def _result(
    X: FloatArray,
    T0: FloatArray,
    E: FloatArray,
    L: FloatArray,
    t: FloatArray,
    *,
    offset: float,
    kept: npt.NDArray[np.intp],
    rmse: float,
    iterations: int,
    mix: FloatArray | None,
    use_offset: bool,
    told: tuple[bool, bool, bool],
    sens: FloatArray,
    p: ScaleFitParams,
) -> Anisotropy:
    """The fit as reported: L = S R split (polar), D the diagonal of S in the axes, its
    rigid part placed by the matched material; the start where nothing was kept or the scale or
    offset ran beyond their bounds."""
    keep = np.zeros(len(X), bool)
    keep[kept] = True
    share = float(keep.mean()) if len(X) else 0.0
    # The polar decomposition L = S R (S symmetric): R the material's rotation.
    U, sv, Vt = np.linalg.svd(L)
    R = U @ Vt
    D = np.diag(E.T @ (U @ np.diag(sv) @ U.T) @ E).copy()
    if (
        not keep.any()
        or mix is None
        or np.any(np.abs(D - 1.0) > p.max_scale_change)
        or abs(offset) > p.start_distance_mm
    ):
        c_cur = X[keep].mean(axis=0) if keep.any() else np.zeros(3)
        return Anisotropy(
            T0.copy(), T0.copy(), np.eye(3), np.ones(3), (False, False, False), False, 0.0, False,
            share, rmse, iterations, c_cur, sens,
        )  # fmt: skip
    c_cur = X[keep].mean(axis=0)
    c_ref = L @ c_cur + t
    return Anisotropy(
        T_ref_cur=make_T(R, c_ref - R @ c_cur),
        T_affine=make_T(L, t),
        strain=L @ R.T,
        axis_scale=D,
        axis_told=told,
        scale_observable=True,
        offset_mm=offset if use_offset else 0.0,
        offset_observable=use_offset,
        overlap_fraction=share,
        rmse_mm=rmse,
        iterations=iterations,
        matched_centroid_mm=c_cur,
        axis_sensitivity_mm=sens,
    )
