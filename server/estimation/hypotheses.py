"""Every PCA frame hypothesis for a run's first estimate (issue 24, point 1): a frame's signs
and, where two eigenvalues nearly tie, its in-plane order are not told by a nearly symmetric
outline, so each proper alternative is tried and the one that matches the reference best kept.

A PCA frame's axes are eigenvectors: each only up to its sign, and two of nearly equal
eigenvalue only up to a rotation between them. Without a previous estimate (the first scan of
a run) the signs come from third moments, which a near-symmetric outline leaves near zero (a
slab's en-face outline is what the A-scan grid samples: its bumps change depths, not the
distribution of points in x and y), so the first estimate flipped by 180° and ICP started on
the wrong side. The hypotheses (``frame_symmetries``): the four right-handed sign flips (the
identity and 180° about each axis) and, where two eigenvalues are within ``near_tie`` of each
other, rotations about the third axis by 90° (a nearly square outline) or by 30° steps
(``round_tie``: a round one), each with and without the flip that keeps that axis's line.

``first_pose`` (``pca+icp``) runs each hypothesis through ICP's coarse scales, ranks them by
the verification measure of ``verify`` (the share of the cloud on the reference's surface,
then its median point-to-plane distance) and runs the finest scale from the best two that
differ; ``choose_pca`` (``pca``) ranks the hypotheses' raw frames the same way against the
reference cloud. Two that match equally well (``HypothesisChoice.ambiguous``) are reported:
the shape itself does not tell them apart.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import numpy.typing as npt

from server.estimation.icp import IcpResult, ReferenceModel, SourceClouds, disagreement, register
from server.estimation.icp_pose import global_init
from server.estimation.icp_size import with_scale
from server.estimation.verify import VerifyParams, match_figures
from server.geometry.pca import PcaFrame
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T

__all__ = ["HypothesisChoice", "choose_pca", "closest", "first_pose", "frame_symmetries"]

#: Consecutive-eigenvalue ratio under which two PCA axes may swap (90° hypotheses about the
#: third): a rectangle's ratio is its aspect squared, so 1.3 is an outline within 14 % of a
#: square. Measured: the slab 1.44, the nearly square slab 1.08-1.09, the round slab and the
#: standing core 1.00-1.03; the paper's samples 2.5 (fly) and more.
NEAR_TIE = 1.3
#: ... and under which the axes' in-plane direction is not told at all (30° steps).
ROUND_TIE = 1.1
#: Two hypotheses tie where their shares differ by no more than this ...
TIE_SHARE = 0.01
#: ... and their median point-to-plane distances by no more than this factor (clean fits of
#: the right side read 1-3 µm at ``rig``; the slab turned over by its bumps, 6-20 µm).
TIE_RESIDUAL = 1.25
#: Two results are different hypotheses where they end this far apart (deg).
APART_DEG = 2.0


@dataclasses.dataclass(frozen=True)
class HypothesisChoice:
    """Which frame hypothesis a first estimate kept, and how clearly."""

    tried: int
    """Hypotheses run (through ICP's coarse scales for ``pca+icp``)."""
    chosen: str
    """The one kept ("pca", "pca-flip-x", "pca-turn-z-90", …, or "global")."""
    share: float
    """Its share of the cloud on the reference's surface."""
    residual_um: float
    """Its median point-to-plane distance to the reference."""
    runner_up: str | None
    """The best hypothesis that ended elsewhere (≥ ``APART_DEG`` away), if any."""
    runner_up_share: float | None
    runner_up_residual_um: float | None
    apart_deg: float | None
    """How far the runner-up's pose lies from the chosen one's."""
    ambiguous: bool
    """The runner-up matches as well: the shape does not tell the two apart."""
    cost_s: float
    """Seconds spent on the hypotheses (all of the first estimate's ICP for ``pca+icp``)."""

    def words(self) -> str | None:
        """What a report says of an ambiguous choice (None: a clear one)."""
        if not self.ambiguous or self.runner_up is None:
            return None
        return (
            f"the first estimate's frame is ambiguous: '{self.chosen}' and '{self.runner_up}' "
            f"({self.apart_deg:.0f}° apart) match the reference equally well "
            f"({100 * self.share:.1f} and {100 * (self.runner_up_share or 0.0):.1f} % of the "
            "points on its surface, "
            f"{self.residual_um:.1f} and {self.runner_up_residual_um or 0.0:.1f} µm): the "
            "sample's shape does not tell which way round it lies"
        )


def _about(axis: int, angle_deg: float) -> FloatArray:
    """The rotation by ``angle_deg`` about the frame's own axis ``axis``."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def frame_symmetries(
    eigen_ratios: npt.ArrayLike, *, near_tie: float = NEAR_TIE, round_tie: float = ROUND_TIE
) -> list[tuple[str, FloatArray]]:
    """(name, R) right-multiplying a PCA frame: the frames its eigenvectors allow, most likely
    first (the moments' own, then the sign flips, then turns between near-tied axes)."""
    out = [("pca", np.eye(3))]
    out += [(f"pca-flip-{'xyz'[k]}", _about(k, 180.0)) for k in range(3)]
    r12, r23 = (float(x) for x in np.asarray(eigen_ratios, dtype=np.float64))
    for ratio, axis, keep in ((r12, 2, 0), (r23, 0, 1)):  # turn about the third axis
        if not ratio < near_tie:
            continue
        step = 30.0 if ratio < round_tie else 90.0
        for k in range(1, round(360.0 / step)):
            angle = k * step
            if angle == 180.0:
                continue  # a sign flip, above
            turn = _about(axis, angle)
            name = f"pca-turn-{'xyz'[axis]}-{angle:g}"
            out.append((name, turn))
            out.append((f"{name}-flip-{'xyz'[keep]}", turn @ _about(keep, 180.0)))
    return out


@dataclasses.dataclass(frozen=True)
class _Scored:
    name: str
    T_oct_sample: FloatArray
    share: float
    residual_mm: float
    res: IcpResult | None = None


def _score(
    reference: ReferenceModel,
    points_mm: FloatArray,
    name: str,
    T_oct_sample: FloatArray,
    *,
    pitch_mm: float,
    verify: VerifyParams,
    res: IcpResult | None = None,
) -> _Scored:
    """The verification measure of one hypothesis's pose: its share on the reference's
    surface and its median point-to-plane distance."""
    fig = match_figures(
        reference, points_mm, T_oct_sample=T_oct_sample, pitch_mm=pitch_mm, params=verify
    )
    sub = points_mm[:: max(1, len(points_mm) // 5000)]
    X = apply_T(reference.T_oct_sample @ invert_T(T_oct_sample), sub)
    return _Scored(name, T_oct_sample, fig.match_share, reference.start_residual_mm(X), res)


def _ties(a: _Scored, b: _Scored) -> bool:
    if abs(a.share - b.share) > TIE_SHARE:
        return False
    lo, hi = sorted((a.residual_mm, b.residual_mm))
    return hi <= TIE_RESIDUAL * max(lo, 1e-4)


def _rank(scored: list[_Scored]) -> list[_Scored]:
    """Best first: a clearly larger share wins, else the smaller residual; a tie keeps the
    hypotheses' own order (the moments' frame first)."""
    best_share = max(s.share for s in scored)
    contenders = [s for s in scored if s.share >= best_share - TIE_SHARE]
    rest = [s for s in scored if s.share < best_share - TIE_SHARE]
    order = sorted(contenders, key=lambda s: s.residual_mm)
    lead = order[0]
    tied = [s for s in contenders if _ties(lead, s)]
    untied = [s for s in order if s not in tied]
    return [*tied, *untied, *sorted(rest, key=lambda s: -s.share)]


def _choice(ranked: list[_Scored], *, tried: int, t0: float) -> HypothesisChoice:
    best = ranked[0]
    other = next(
        (s for s in ranked[1:] if disagreement(s.T_oct_sample, best.T_oct_sample)[0] > APART_DEG),
        None,
    )
    return HypothesisChoice(
        tried=tried,
        chosen=best.name,
        share=best.share,
        residual_um=1000.0 * best.residual_mm,
        runner_up=None if other is None else other.name,
        runner_up_share=None if other is None else other.share,
        runner_up_residual_um=None if other is None else 1000.0 * other.residual_mm,
        apart_deg=None if other is None else disagreement(other.T_oct_sample, best.T_oct_sample)[0],
        ambiguous=other is not None and _ties(best, other),
        cost_s=time.perf_counter() - t0,
    )


def choose_pca(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    frame: PcaFrame,
    pitch_mm: float,
    verify: VerifyParams = VerifyParams(),
) -> tuple[FloatArray, HypothesisChoice]:
    """``method="pca"``'s first estimate: of the frame's hypotheses, the one whose frame maps
    the cloud best onto the reference (the same measure as ``first_pose``'s), and the choice."""
    t0 = time.perf_counter()
    P = np.asarray(points_mm, dtype=np.float64)
    T = frame.T_oct_sample
    scored = [
        _score(reference, P, name, T @ make_T(R), pitch_mm=pitch_mm, verify=verify)
        for name, R in frame_symmetries(frame.eigen_ratios)
    ]
    ranked = _rank(scored)
    return ranked[0].T_oct_sample, _choice(ranked, tried=len(scored), t0=t0)


def first_pose(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    frame: PcaFrame,
    pitch_mm: float,
    verify: VerifyParams = VerifyParams(),
) -> tuple[FloatArray, IcpResult, HypothesisChoice]:
    """``pca+icp``'s first estimate (no previous one): each frame hypothesis through ICP's
    coarse scales, ranked by the verification measure; the finest scale from the best two
    that differ, ranked again; the global start where even the best fits badly
    (``IcpParams.min_init_fitness``, as ``refine_pose``); then the scale fit. The pose, the
    ICP result and the choice."""
    t0 = time.perf_counter()
    P = np.asarray(points_mm, dtype=np.float64)
    p = reference.params
    source = SourceClouds.of(P, p)
    T_ref = reference.T_oct_sample
    hypotheses = frame_symmetries(frame.eigen_ratios)
    coarse = []
    for name, R in hypotheses:
        T_init = T_ref @ invert_T(frame.T_oct_sample @ make_T(R))
        res = register(reference, source, T_init=T_init, init=name, scales="coarse")
        T = invert_T(res.T_ref_cur) @ T_ref
        coarse.append(_score(reference, P, name, T, pitch_mm=pitch_mm, verify=verify, res=res))
    finalists: list[_Scored] = []
    for s in _rank(coarse):
        if all(disagreement(s.T_oct_sample, f.T_oct_sample)[0] > APART_DEG for f in finalists):
            finalists.append(s)
        if len(finalists) == 2:
            break
    fine = []
    for s in finalists:
        assert s.res is not None
        res = register(reference, source, T_init=s.res.T_ref_cur, init=s.name, scales="fine")
        T = invert_T(res.T_ref_cur) @ T_ref
        fine.append(_score(reference, P, s.name, T, pitch_mm=pitch_mm, verify=verify, res=res))
    ranked = _rank(fine)
    best = ranked[0].res
    assert best is not None
    if best.fitness < p.min_init_fitness:
        T_global = global_init(reference, source)
        res = register(reference, source, T_init=T_global, init="global", scales="coarse")
        res = register(reference, source, T_init=res.T_ref_cur, init="global", scales="fine")
        T = invert_T(res.T_ref_cur) @ T_ref
        ranked = _rank(
            [*fine, _score(reference, P, "global", T, pitch_mm=pitch_mm, verify=verify, res=res)]
        )
        best = ranked[0].res
        assert best is not None
    final = dataclasses.replace(best, candidates=len(hypotheses) + 1, candidates_run=len(coarse))
    if p.scale_fit:
        final = with_scale(reference, source, final)
    choice = _choice(ranked, tried=len(coarse), t0=t0)
    return invert_T(final.T_ref_cur) @ T_ref, final, choice


def closest(frame: PcaFrame, T_previous: npt.ArrayLike) -> FloatArray:
    """``method="pca"`` while servoing: of the frame's hypotheses, the one closest to the last
    estimate (which may be one a near tie turned: the per-axis sign test alone would compare
    swapped axes)."""
    T_prev = np.asarray(T_previous, dtype=np.float64)
    T = frame.T_oct_sample
    options = [T @ make_T(R) for _, R in frame_symmetries(frame.eigen_ratios)]
    return min(options, key=lambda X: disagreement(X, T_prev)[0])
