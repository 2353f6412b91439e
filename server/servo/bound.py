"""How close a job ended (issue 23, point 2): the final error estimate from its last scans and
a 95 % bound on the true error, and whether the series was still changing.

Each scan i of the last n gives its pose error e_i (mm x3, deg x3, the paper's sign). The
platform moved after it by the steps the loop commanded; with Δ_i the change those steps make
to the error up to the end (the sum of −twist·Δt·scale after scan i), y_i = e_i + Δ_i is scan
i's estimate of the *final* error: y_i = x_end + n_i with n_i the scan's noise, whatever the
loop did in between (a dead-beat step passes a scan's noise into the pose; this takes it
back out). So the last scans need not be taken at rest.

- **Estimate**: the mean ȳ of the y_i.
- **Its uncertainty per axis**: u² = v (1/n + ρ), with v one scan's variance. Where the
  estimator's own σ (``pose_std``, pca+icp: what the residuals say) is calibrated over many
  runs (``prior`` (k², ν₀): one scan's variance k²σ², worth ν₀ degrees of freedom), v pools
  k²σ² with the scatter s² of the y_i on their n − 1 (a scaled-χ² prior's posterior, on
  ν₀ + n − 1 degrees): the fast strategy's 2-5 scans on the reference's grid alone say
  little of their variance, a vibrating run's wide scatter still widens it. Else v is the
  larger of s² (n − 1 normalised) and σ². ρ: the *reference's* own error, which no number
  of scans averages away (``pca``: every PCA frame is compared with the reference's PCA
  frame, one scan of the same kind, ρ = 1 of the scatter: a prediction interval's 1 + 1/n;
  pca+icp: 1/k², the reference's own σ², ``trace_bound.REFERENCE_SHARE``). Where it is one draw
  every scan shares (ICP's one reference cloud, ``shared_draw``) it is in the bound but
  not in what the verdicts weigh (``EndBound.judged``): it is the same in every scan.
- **The 95 % radius** of a part (translation, rotation): the 95 % quantile of Σ u_k² z_k² by
  Satterthwaite's match (g χ²_h, g = Σu⁴/Σu², h = (Σu²)²/Σu⁴), with h·F(h, n − 1) for χ²_h
  on the degrees of freedom v was estimated on (few scans give a wider radius);
  2 scans at least where the estimator gives no σ of its own (``pca``).
- **The bound**: |ȳ| + radius + what the scatter cannot see but can be measured: the
  realised steps differ from the commanded ones by the hand-eye calibration's rotation error
  (``CALIBRATION_DEG``: the rig's bound), sin δ · |mean Δ|; and a method's error against the
  truth that repeats from scan to scan (``bias``: measured where a truth is known, the
  simulator's; ``trace_bound.UNSEEN_BIAS``); and, in quadrature with the radius, ``pca``'s frame
  error that repeats at one pose about the axes its sample's shape holds weakly
  (``pca_frame``: an elongated sample's roll about its long axis).
- **Still changing**: the series' slope, or the means of its first and second halves,
  differ from none by more than its scatter explains (t-tests per axis, Bonferroni over both
  and the 6 axes at 5 %): a drift, a jump, a robot that does not follow. Such a series is
  no floor, unless its change lies within ``DRIFT_SHARE`` of the estimate's own floor in
  each part (its scan-to-scan radius and the method's bias): then the bound carries it
  (``pca``'s frames move with the pose, so its scans are not independent and a drift of a
  few hundredths of a degree in a ±1° bound reads significant), or within the job's
  tolerance in each part (a sample that moved by less than the tolerance over its last
  scans: the bound says so, the verdict need not fail).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from server.geometry.transforms import FloatArray

__all__ = ["CALIBRATION_DEG", "EndBound", "end_bound", "still_changing"]

#: The hand-eye calibration's rotation error the rig is built for (``SafetyEnvelope``'s
#: bound): a commanded step is realised turned by up to this.
CALIBRATION_DEG = 2.0
#: The bound's level, and the false alarm rate of the still-changing test (over all axes).
LEVEL = 0.95
CHANGE_ALPHA = 0.05
#: A change within this share of the bound's own radius (each part) is carried by the bound,
#: not taken for a series with no floor (``_drift_carried``).
DRIFT_SHARE = 0.5
_PARTS = (slice(0, 3), slice(3, 6))


@dataclasses.dataclass(frozen=True)
class EndBound:
    """A job's final error estimate and its 95 % bound, from its last scans."""

    estimate: FloatArray
    """(6,) the final error estimate: t (mm x3) and θu (deg x3), reference − current."""
    bound_t_mm: float
    """95 % bound on the true |t* − t| at the end (mm)."""
    bound_r_deg: float
    """95 % bound on the true rotation angle at the end (deg)."""
    radius_t_mm: float
    """The estimate's own 95 % radius (mm): the bound less |estimate| and the unseen part."""
    radius_r_deg: float
    """(deg)"""
    n_scans: int
    """Scans it was made from."""
    changing: str | None = None
    """Why the series was still changing, in words (None: it was not, or too short to tell)."""
    reference_t_mm: float = 0.0
    """What the reference's own error, one draw every scan of the job shares, adds to
    ``bound_t_mm`` (mm): in the bound, left out of the verdicts (``judged``)."""
    reference_r_deg: float = 0.0
    """(deg)"""
    table_um: float | None = None
    """The most table motion its scans' plates read (µm rms; None: none read): the words say
    what a moving table leaves (``settle.settled_words``)."""

    @property
    def t_mm(self) -> float:
        return float(np.linalg.norm(self.estimate[:3]))

    @property
    def r_deg(self) -> float:
        return float(np.linalg.norm(self.estimate[3:]))

    @property
    def judged(self) -> tuple[float, float]:
        """The bound (mm, deg) the verdicts weigh: less the reference's shared draw, which
        is the same in every scan, so no more scans, no other end and no drift change it
        (the reported bound carries it)."""
        return self.bound_t_mm - self.reference_t_mm, self.bound_r_deg - self.reference_r_deg

    def to_json(self) -> dict[str, Any]:
        """The job's and the demo's form (µm and deg)."""
        return {
            "final_error_estimate": {"t_um": 1000.0 * self.t_mm, "r_deg": self.r_deg},
            "bound95": {"t_um": 1000.0 * self.bound_t_mm, "r_deg": self.bound_r_deg},
            "n_scans": self.n_scans,
            "changing": self.changing,
        }


def _radius(u2: FloatArray, dof: float) -> float:
    """95 % quantile of |Σ u_k z_k e_k| (z standard normal, variances ``u2``) with the
    variances estimated on ``dof`` degrees of freedom (inf: known)."""
    total, fourth = float(np.sum(u2)), float(np.sum(u2**2))
    if total <= 0.0:
        return 0.0
    g, h = fourth / total, total**2 / fourth
    q = h * stats.f.ppf(LEVEL, h, dof) if math.isfinite(dof) else stats.chi2.ppf(LEVEL, h)
    return math.sqrt(g * float(q))


def _pooled(
    scatter2: FloatArray, sigma2: FloatArray, *, n: int, prior: tuple[float, float] | None
) -> tuple[FloatArray, float] | None:
    """One scan's variance per axis and its degrees of freedom, where the estimator's own σ
    is calibrated (``prior``: (k², ν₀), one scan's variance k²σ² as measured over many runs,
    worth ν₀ degrees of freedom): pooled with this series' scatter on its n − 1 (a
    scaled-χ² prior's posterior). None: no prior, or no σ to scale."""
    if prior is None or not np.any(sigma2 > 0.0):
        return None
    scale2, dof0 = prior
    dof = dof0 + max(n - 1, 0)
    return (dof0 * scale2 * sigma2 + max(n - 1, 0) * scatter2) / dof, dof


def still_changing(y: FloatArray) -> str | None:
    """Words when ``y`` (n, 6) drifts (its least-squares slope) or jumps (its halves' means)
    beyond its scatter on any axis: each a t-test on n − 2 degrees of freedom, Bonferroni
    over the two tests and six axes (None: neither, or fewer than 4 scans)."""
    change = _change(y)
    return None if change is None else change[0]


def _change(y: FloatArray) -> tuple[str, FloatArray] | None:
    """``still_changing``'s words and, per axis that changed beyond its scatter, how far the
    series moved over its span (the larger of its slope's and its halves' reading; 0 on the
    others); None: none did."""
    n = len(y)
    if n < 4:
        return None
    limit = float(stats.t.ppf(1.0 - CHANGE_ALPHA / 24.0, n - 2))
    i = np.arange(n, dtype=np.float64) - (n - 1) / 2.0
    slope = i @ (y - y.mean(axis=0)) / float(i @ i)
    residual = y - y.mean(axis=0) - np.outer(i, slope)
    se_slope = np.sqrt(np.sum(residual**2, axis=0) / (n - 2) / float(i @ i))
    a, b = y[: n // 2], y[n // 2 :]
    pooled = np.sum((a - a.mean(axis=0)) ** 2, axis=0) + np.sum((b - b.mean(axis=0)) ** 2, axis=0)
    se_step = np.sqrt(pooled / (n - 2) * (1.0 / len(a) + 1.0 / len(b)))
    step = b.mean(axis=0) - a.mean(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.maximum(
            np.where(se_slope > 0.0, np.abs(slope) / se_slope, 0.0),
            np.where(se_step > 0.0, np.abs(step) / se_step, 0.0),
        )
    worst = int(np.argmax(t))
    if t[worst] <= limit:
        return None
    name = ("t_x", "t_y", "t_z", "θu_x", "θu_y", "θu_z")[worst]
    size = f"{1000 * step[worst]:+.1f} µm" if worst < 3 else f"{step[worst]:+.3f}°"
    words = (
        f"the last {n} scans were still changing ({name} moved {size} from their first half "
        "to their second, beyond their scatter): a drift, a jump or a robot not following"
    )
    # Only the axes that changed beyond their scatter: the others' is in the radius already.
    return words, np.where(t > limit, np.maximum(np.abs(slope) * (n - 1), np.abs(step)), 0.0)


def end_bound(
    finals: npt.ArrayLike,
    *,
    moved: npt.ArrayLike,
    stds: npt.ArrayLike | None = None,
    bias: tuple[float, float] = (0.0, 0.0),
    defined: tuple[float, float] = (0.0, 0.0),
    reference_share: float = 0.0,
    shared_draw: bool = False,
    calibration_deg: float = CALIBRATION_DEG,
    prior: tuple[float, float] | None = None,
    repeat_deg2: npt.ArrayLike | None = None,
    tol: tuple[float, float] | None = None,
) -> EndBound | None:
    """The bound from the last scans' estimates of the final error ``finals`` (n, 6; mm, deg:
    y_i = e_i + Δ_i), ``moved`` (n, 6): Δ_i, the change the commanded steps after each scan
    made to the error up to the end, and ``stds`` (n, 6): each estimate's own std (None: the
    estimator gives none); ``bias``: (mm, deg) the method's error that no scatter shows, as
    measured against a truth, added to the bound; ``defined``: (mm, deg) how far a changed
    sample's pose is defined, added to the bound but no floor a drift may hide in
    (``_drift_carried``); ``reference_share``: how much of one scan's
    variance the reference's own estimate adds that no averaging removes (1: a frame against
    a frame, ``pca``); ``shared_draw``: that share is one draw every scan shares (ICP's
    reference cloud), so the verdicts leave it out (``EndBound.judged``, and the drift is
    weighed without it); ``prior``: (k², ν₀), one scan's variance as k² times its own std²,
    worth ν₀ degrees of freedom (None: the scatter or the std, the larger);
    ``repeat_deg2``: (3,) known variances (deg²) of a rotation error that repeats at one pose
    and changes with it (``pca_frame``: ``pca``'s frame about its weakly held axes), its
    95 % radius added to the rotation's in quadrature, in what the verdicts weigh too but no
    floor a drift may hide in; ``tol``: the job's tolerances (mm, deg): a drift within them
    in each part is carried too (``_drift_carried``). None where nothing can be said: no
    scan, or one scan without its own std."""
    y = np.asarray(finals, dtype=np.float64).reshape(-1, 6)
    d = np.asarray(moved, dtype=np.float64).reshape(-1, 6)
    n = len(y)
    sigma2 = np.zeros(6)
    if stds is not None:
        s = np.asarray(stds, dtype=np.float64).reshape(-1, 6)
        sigma2 = np.mean(s**2, axis=0) if len(s) else sigma2
    if n == 0 or (n < 2 and not np.any(sigma2 > 0.0)):
        return None
    mean = y.mean(axis=0)
    scatter2 = y.var(axis=0, ddof=1) if n >= 2 else np.zeros(6)
    pooled = _pooled(scatter2, sigma2, n=n, prior=prior)
    repeat = None if repeat_deg2 is None else np.asarray(repeat_deg2, dtype=np.float64)
    unseen = math.sin(math.radians(calibration_deg))
    radii, own, bounds, floors = [], [], [], []
    for part, floor, loose in zip(_PARTS, bias, defined, strict=True):
        if pooled is not None:
            u2, shared, dof = pooled[0] / n, pooled[0] * reference_share, pooled[1]
        else:  # from the scatter (n − 1 degrees of freedom) where it is the larger
            # The mean's variance, and the reference's own error where it enters whole.
            u2, shared = np.maximum(scatter2, sigma2) / n, reference_share * scatter2
            scattered = n >= 2 and float(np.sum(scatter2[part])) >= float(np.sum(sigma2[part]))
            dof = float(n - 1) if scattered else math.inf
        r = _radius((u2 + shared)[part], dof)
        radii.append(r)
        # The radius the verdicts weigh: a shared draw is the same in every scan.
        own.append(_radius(u2[part], dof) if shared_draw else r)
        realised = unseen * float(np.linalg.norm(d[:, part].mean(axis=0)))
        if part.start == 3 and repeat is not None:  # independent of the scans' scatter
            r = math.hypot(r, _radius(repeat, math.inf))
        bounds.append(float(np.linalg.norm(mean[part])) + r + realised + floor + loose)
        floors.append(floor)
    changing, bounds = _drift_carried(_change(y), bounds=bounds, floors=own, bias=floors, tol=tol)
    return EndBound(
        estimate=mean,
        bound_t_mm=bounds[0],
        bound_r_deg=bounds[1],
        radius_t_mm=radii[0],
        radius_r_deg=radii[1],
        n_scans=n,
        changing=changing,
        reference_t_mm=radii[0] - own[0],
        reference_r_deg=radii[1] - own[1],
    )


def _drift_carried(
    change: tuple[str, FloatArray] | None,
    *,
    bounds: list[float],
    floors: list[float],
    bias: list[float],
    tol: tuple[float, float] | None = None,
) -> tuple[str | None, list[float]]:
    """A change its scans show, beyond their scatter but within ``DRIFT_SHARE`` of the
    estimate's own floor in each part (its scan-to-scan radius ``floors`` and the method's
    ``bias``, which no scan resolves), is carried by the bound (the end may sit that far from
    the series' mean) rather than taken for no floor: a scan-to-scan correlated estimate
    (``pca``'s frames, which move with the pose) drifts by a little of its wide scatter, and
    the t-test, which takes its scans for independent, calls that significant (the paper's
    branch at ``rig``: 0.033° within a ±1.12° bound, the job failed while 0.23° off; the fly
    3.4 µm within ±52 µm, of which its radius 5 µm, truly 10 µm off). The reference's shared
    draw is no part of that floor: it does not change between scans.

    A change within the job's tolerance ``tol`` in each part is carried as well: what the
    scans saw is a sample that moved by less than the tolerance over them, which the bound
    can say, not a series with no floor (changed test 4, the branch shrunk 3 %: t_x moved
    3.1 µm over its last 5 scans at a 10 µm tolerance, and the job failed "still changing"
    while truly 5.1 µm / 0.067° off)."""
    if change is None:
        return None, bounds
    words, moved_by = change
    drift = [float(np.linalg.norm(moved_by[part])) for part in _PARTS]
    scale = [f + b for f, b in zip(floors, bias, strict=True)]
    if tol is not None:
        scale = [max(s, t / DRIFT_SHARE) for s, t in zip(scale, tol, strict=True)]
    if all(m <= DRIFT_SHARE * s for m, s in zip(drift, scale, strict=True)):
        return None, [b + m for b, m in zip(bounds, drift, strict=True)]
    return words, bounds
