"""Does an estimate match its reference? A check that does not depend on the method (issue 21,
point 3): the current cloud mapped by the estimated relative pose into the reference's frame
(``T_ref · inv(T_cur)``) is laid on the reference surface, and two shares are counted.

- ``match_share``: the share of the current points within ``match_mm`` (point to plane) of
  the reference surface. An estimate of the right sample has most of its points there, for
  ``pca`` too (the share measures whether the estimate maps the cloud onto the reference,
  not how far the estimate is from the truth); a cloud of something else (a bright plane
  spanning the field, another sample, a mirror image) has few, whatever pose it was given.
- ``coverage``: the share of the reference's core surface with a mapped current point within
  ``coverage_mm`` plus half a diagonal of the current grid's pitch: what of the reference
  was seen again. A sample that lost parts covers less and still matches what it shows.

ICP's fitness is the first share at its own finest distance *after* ICP moved the cloud: it
says nothing of ``pca``, and a fitness of 0 left ICP's pose where it started (the ant's 988 µm
case: a bright line at 0.2 mm depth made the whole field "surface", ICP matched nothing, the
global start was the identity and the estimate was exactly the reference pose).

Two uses. An estimate whose share (or ICP's fitness) is under ``min_share`` matched nothing:
the estimator gives it no pose, the loop takes it as a failed scan. A scan on the reference's
grid whose estimate reads within ``verify_within`` tolerances, or that touches the field of
view's border near the reference, must pass ``verdict_*`` to be used: a verdict comes only
from scans that match. Measured at ``rig`` realism (``octservo demo``-style runs, seed 0;
shares at 50 µm, coverage at 50 µm + half a pitch diagonal):

- unchanged samples (the paper's trials, pca+icp and pca, fast and paper strategies, full and
  half presets; 384 scans within 3x the tolerance on the reference's grid): share >= 0.982,
  coverage >= 0.852 (pca+icp; pca >= 0.974), ICP fitness >= 0.985; at the quarter preset
  share >= 0.890 where the truth was within 3x too;
- changed samples (``--trials changed``, pca+icp, full and half): share >= 0.983, coverage
  >= 0.705 (a fifth cut off), fitness >= 0.983; put back partly outside the field of view
  (``--trials offset``): share >= 0.983, coverage >= 0.851;
- all scans of those runs, far ones included: share >= 0.88 (pca+icp) and >= 0.26 (pca: its
  frame far from the reference maps the cloud less well), >= 0.13 at the quarter preset;
- adversarial volumes (``tests/kits/adversarial_kit.py``, half preset): a bright line or plane
  spanning the field 0.00-0.04; another sample put back 0.19-0.60 (0.21-0.34 near the goal);
  the field dark beyond the ant's middle: share 0.99-1.00 with coverage 0.55-0.63; a mirror
  image 0.13-0.99 (the ant is nearly symmetric), which the loop's mirrored steps never bring
  to a verdict;
- the quarter preset's false verdicts (pca: 70 µm / 6.7° and 172 µm / 3.7° true error while
  the estimate read within tolerance): share 0.70-0.79.

With these thresholds no scan of a clean run was refused (the sets above again, both methods,
both strategies at the half preset, fast at the full), and the quarter preset's two false
verdicts became failures in words (``verify_words``: what such a scan shows, and a remedy).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from server.devices.presets import ScanPreset
from server.estimation.artefacts import ArtefactReport
from server.estimation.fast import nearest
from server.estimation.fast.nearest import CellIndex
from server.estimation.icp import NORMAL_MAX_NN, ReferenceModel
from server.estimation.icp_normals import incidence_cos
from server.estimation.quality import PoseQuality
from server.estimation.uncertainty import pose_uncertainty
from server.estimation.verify_words import (
    ascans_of,
    border_words,
    field_plane,
    field_plane_words,
    seen_words,
    unmatched_words,
)
from server.geometry.transforms import FloatArray, apply_T, invert_T, pose_error

__all__ = [
    "MatchFigures",
    "VerifyParams",
    "border_words",
    "field_plane",
    "match_figures",
    "match_quality",
    "scan_problem",
]


@dataclasses.dataclass(frozen=True)
class VerifyParams:
    """The match check's distances and thresholds (the measurements: the module's docstring)."""

    match_mm: float = 0.05
    """A current point matches where the reference surface lies this close (point to plane):
    above ``pca``'s accuracy (~50 µm, 0.4°), which this check must not judge."""
    neighbour_mm: float = 0.15
    """… and a reference point lies this close at all (the plane is that point's)."""
    coverage_mm: float = 0.05
    """A reference point is seen again where a mapped current point lies this close (plus
    half a diagonal of the current grid's lateral pitch)."""
    max_points: int = 20000
    """The current cloud is subsampled (every k-th point) beyond this."""
    min_share: float = 0.1
    """Under this share (or ICP fitness) the estimate matched nothing: no pose, a failed scan.
    Clean scans read >= 0.13; a plane spanning the field 0.00-0.04."""
    verdict_share: float = 0.9
    """A scan near the goal is used only with at least this share (clean >= 0.98 at the half
    and full presets, 0.89 at the quarter; another sample <= 0.35) …"""
    verdict_coverage: float = 0.6
    """… at least this share of the reference seen again (unchanged >= 0.85, a fifth cut off
    >= 0.70; half the field dark 0.55-0.65) …"""
    verdict_fitness: float = 0.8
    """… and, for ``pca+icp``, at least this ICP fitness (clean >= 0.98 near the goal)."""
    verify_within: float = 3.0
    """Scans on the reference's grid whose estimate reads within this many tolerances (the
    larger of the two ratios) are the ones checked against the ``verdict_*`` figures: a
    verdict needs its last scan within one, so it is always checked."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_share <= self.verdict_share <= 1.0:
            raise ValueError("need 0 <= min_share <= verdict_share <= 1")
        if self.verify_within < 1.0:
            raise ValueError("verify_within must be >= 1: every verdict's scan is checked")


@dataclasses.dataclass(frozen=True)
class MatchFigures:
    """How an estimate's cloud lies on the reference surface."""

    match_share: float
    """Share of the current points within ``match_mm`` of the reference surface (a minority
    of steep ones with none of it near left out: ``MAX_UNSEEN_STEEP``)."""
    coverage: float
    """Share of the reference's core surface seen again."""
    matched: bool = True
    """Whether the estimate matched anything at all (``match_quality``: the floor)."""
    pose_std: FloatArray | None = None
    """(6,) the estimate's std per axis, mm x3 and deg x3 in the ``oct`` frame, from the
    matched points' information matrix and residuals (``uncertainty``)."""
    pose_cov: FloatArray | None = None
    """(6, 6) the estimate's whole covariance in the same units (``pose_uncertainty``)."""


def match_figures(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    T_oct_sample: npt.ArrayLike,
    pitch_mm: float,
    params: VerifyParams = VerifyParams(),
    with_std: bool = True,
) -> MatchFigures:
    """The shares of ``points_mm`` (oct frame, now) mapped by the estimate ``T_oct_sample``
    onto ``reference``; ``pitch_mm``: the current grid's lateral pitch. A few ms (the current
    cloud subsampled to ``max_points``, one query each way)."""
    P = np.asarray(points_mm, dtype=np.float64)
    T = np.asarray(T_oct_sample, dtype=np.float64)
    if len(P) == 0 or not np.all(np.isfinite(T)):
        return MatchFigures(0.0, 0.0)
    if len(P) > params.max_points:
        P = P[:: math.ceil(len(P) / params.max_points)]
    X = apply_T(reference.T_oct_sample @ invert_T(T), P)
    index = reference.coarse_index
    d, j = index.query(X, k=1, distance_upper_bound=params.neighbour_mm)
    near = np.isfinite(d)
    normals = np.asarray(reference.cloud_coarse.normals)
    q, nq = index.data[j[near]], normals[j[near]]
    plane = np.abs(np.einsum("ij,ij->i", X[near] - q, nq))
    on = plane <= params.match_mm
    share = float(np.count_nonzero(on)) / _counted(reference, P, near)
    uncertainty = None
    if with_std:  # the registration's (``pca+icp``): a PCA frame is not this fit's minimiser
        uncertainty = pose_uncertainty(
            X[near][on],
            q[on],
            nq[on],
            origin=reference.T_oct_sample[:3, 3],
            T_oct_ref=reference.T_oct_sample,
            T_oct_cur=T,
        )
    reach = params.coverage_mm + pitch_mm / math.sqrt(2.0)
    core = reference.core_mm
    # A cell grid (``fast.nearest``): cKDTree's answer in about half its time (issue 27).
    index_X = CellIndex(X, reach / 2.0, columns=True) if nearest.available else cKDTree(X)
    dc, _ = index_X.query(core, k=1, distance_upper_bound=reach)
    coverage = float(np.mean(np.isfinite(dc))) if len(core) else 0.0
    return MatchFigures(
        match_share=share,
        coverage=coverage,
        pose_std=None if uncertainty is None else uncertainty[0],
        pose_cov=None if uncertainty is None else uncertainty[1],
    )


#: A minority of steep points (faces beyond ``IcpParams.max_incidence_deg`` of the beam, none
#: of the reference's surface near) are left out of ``match_share``: a wall seen at grazing
#: incidence returns in one session and not in another. A standing core put back (issue 24,
#: the standing-core subset, seed 2, trial 4; half) showed a wall its reference had not:
#: 28 % of its points steep, 22 % of those on the reference's surface, the flat ones all,
#: so its share read 0.78 on every scan near the goal and the job failed "matches its
#: reference too little for a verdict". More than this share of the cloud so seen is a view
#: mostly of faces the reference never showed: all of it counts then.
MAX_UNSEEN_STEEP = 1.0 / 3.0


def _counted(reference: ReferenceModel, P: FloatArray, near: npt.NDArray[np.bool_]) -> int:
    """How many of the current points ``P`` (oct frame, now) ``match_share`` counts: all but
    a minority of steep ones with no reference point near (``MAX_UNSEEN_STEEP``)."""
    p = reference.params
    far = np.flatnonzero(~near)
    if len(far) == 0:  # every point has the reference near: none is left out, no normal asked
        return len(P)
    # The normals of the far points only (their neighbours all of the cloud's: the same values).
    cos_z = incidence_cos(P, radius_mm=p.normal_radius_mm, max_nn=NORMAL_MAX_NN, at=far)
    if cos_z is None:  # off a grid: all of them
        return len(P)
    unseen = int(np.count_nonzero(cos_z < math.cos(math.radians(p.max_incidence_deg))))
    return len(P) - unseen if unseen <= MAX_UNSEEN_STEEP * len(P) else len(P)


def match_quality(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    T_oct_sample: npt.ArrayLike,
    pitch_mm: float,
    fitness: float | None,
    params: VerifyParams = VerifyParams(),
) -> MatchFigures:
    """An estimate's ``match_figures`` and whether it matched anything at all: its share and
    ICP's ``fitness`` (where there is one) at least ``min_share``; its uncertainty with a
    fitness (a registration's)."""
    fig = match_figures(
        reference,
        points_mm,
        T_oct_sample=T_oct_sample,
        pitch_mm=pitch_mm,
        params=params,
        with_std=fitness is not None,
    )
    floor = params.min_share
    matched = fig.match_share >= floor and (fitness is None or fitness >= floor)
    return dataclasses.replace(fig, matched=matched)


def verdict_problem(
    *,
    share: float | None,
    coverage: float | None,
    fitness: float | None,
    params: VerifyParams,
    plane: Callable[[], tuple[float, float] | None],
) -> str | None:
    """Why a scan near the goal cannot be used for a verdict (None: it matches enough);
    ``plane``: the flat surface spanning the field in its cloud, if any (looked for only
    when there is a problem to explain)."""
    low_share = share is not None and share < params.verdict_share
    low_cover = coverage is not None and coverage < params.verdict_coverage
    low_fit = fitness is not None and fitness < params.verdict_fitness
    if not (low_share or low_cover or low_fit):
        return None
    need = (
        f"{100 * params.verdict_share:.0f} %, {100 * params.verdict_coverage:.0f} % and "
        f"{params.verdict_fitness:.2f} are needed"
    )
    seen = (
        f"the scan matches its reference too little for a verdict "
        f"({seen_words(share, coverage, fitness)}; {need})"
    )
    spanning = plane()
    if spanning is not None:
        return f"{seen}: {field_plane_words(*spanning)}"
    if low_cover and not (low_share or low_fit):
        return (
            f"{seen}: what is seen matches, but much of the sample is not seen: hidden (by "
            "something over it, a dark part of the field), out of the field of view, or lost "
            "since the reference? Check the view and the sample, then start again"
        )
    return (
        f"{seen}: another sample, a mirror image, something else in view, or a pose estimate "
        "gone wrong? Check that the sample on the platform is this reference's and what else "
        "is in view, then start again"
    )


def _fit_failed(q: PoseQuality, params: VerifyParams) -> bool:
    """An unmatched estimate whose cloud matches as a verdict's would, ICP's fitness alone
    under the floor: the registration failed, not the sample."""
    share, cover, fit = q.match_share, q.reference_coverage, q.icp_fitness
    if share is None or cover is None or fit is None:
        return False
    return (
        share >= params.verdict_share
        and cover >= params.verdict_coverage
        and fit < params.min_share
    )


def scan_problem(
    quality: PoseQuality,
    points_mm: npt.ArrayLike,
    *,
    grid: ScanPreset,
    T_oct_sample: npt.ArrayLike | None = None,
    T_reference: npt.ArrayLike | None = None,
    tolerances: tuple[float, float] = (math.inf, math.inf),
    on_reference_grid: bool = False,
    used_at_border_within_mm: float | None = None,
    params: VerifyParams = VerifyParams(),
    artefacts: ArtefactReport | None = None,
) -> str | None:
    """Why a scan on ``grid`` cannot be used, in words with a remedy (None: it can). The
    sample moved during the scan beyond correction (``artefacts``: a rescan); it
    matched nothing of the reference; or, on the reference's grid, its estimate reads near the
    goal (within ``verify_within`` ``tolerances`` of ``T_reference``) or its cloud touches the
    field of view's border within ``used_at_border_within_mm`` of it (where the fast strategy
    uses it as it is: the reference's own cloud may touch it), and it matches too little for a
    verdict. Farther from the goal the view differs from the reference's: the floor alone is
    asked. Without figures (no reference model) or poses, only ``matched`` is."""

    def plane() -> tuple[float, float] | None:
        return field_plane(points_mm, ascans=ascans_of(grid), dz_mm=grid.voxel_size_um[2] / 1000.0)

    q = quality
    if artefacts is not None and artefacts.rescan:
        return f"the scan is taken again: {artefacts.words()}"
    if not q.matched:
        return unmatched_words(
            share=q.match_share,
            coverage=q.reference_coverage,
            fitness=q.icp_fitness,
            plane=plane(),
            artefacts=artefacts,
            registration_failed=_fit_failed(q, params),
        )
    if q.match_share is None or not on_reference_grid or T_oct_sample is None:
        return None
    if T_reference is None:  # a pose's figures alone: nothing to be near
        return None
    T, T_ref = np.asarray(T_oct_sample, float), np.asarray(T_reference, float)
    e = pose_error(T_ref, T)
    near = max(
        float(np.linalg.norm(e[:3])) / tolerances[0], float(np.linalg.norm(e[3:])) / tolerances[1]
    )
    offset_mm = float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))
    border = (
        q.touches_fov_border
        and used_at_border_within_mm is not None
        and offset_mm <= used_at_border_within_mm
    )
    if near > params.verify_within and not border:
        return None
    problem = verdict_problem(
        share=q.match_share,
        coverage=q.reference_coverage,
        fitness=q.icp_fitness,
        params=params,
        plane=plane,
    )
    if problem is None or near <= params.verify_within:
        return problem
    return f"the sample touches the field of view's border near its reference, and {problem}"
