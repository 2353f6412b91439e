"""The current pose by ICP onto the reference: candidates, the global start (the size fits after
the rigid result: ``icp_size``).

The registration itself (clouds, scales, ``register``) is ``icp``; this module chooses where
it starts and what its result means (SPEC §2.5, issues 9 and 11).

Changed tissue (issue 9, ``icp_size``): after the finest scale, a trimmed similarity fit
(``icp_scale``) measures a size change where the view can tell one; the finest scale then
runs again on the current cloud scaled by it about its matched material's centroid, so a
shrinkage is reported (``scale_change_pct``) rather than slid into the pose. The share of the
reference's core matched after the fit tells a sample that lost parts.

Initialisation (``refine_pose``): the PCA frame of the current cloud can flip (a sign or
an axis swap) when the sample has changed, so a PCA initialisation whose rotation disagrees
with the previous estimate's is never used; without a previous estimate, the PCA frame's
sign flips are tried too. All candidates run the coarse scales; the best fit goes on.

Speed (issue 11, ``IcpParams.fast``; ``fast=False`` keeps the path above as the oracle): with
a previous estimate the finest scale runs straight from the first candidate when it starts
close (the steady state); the coarse scales stop once they no longer move the pose (they
end in a limit cycle that Open3D's criteria never stop), and a candidate that starts where
an earlier one's coarse scales ended is not run again.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
import open3d as o3d

from server.estimation.icp import (
    IcpParams,
    IcpResult,
    ReferenceModel,
    SourceClouds,
    _reg,
    _with_normals,
    disagreement,
    register,
)
from server.estimation.icp_size import with_scale
from server.estimation.o3d_threads import one_thread
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T


def initialisations(
    reference: ReferenceModel,
    *,
    T_pca: npt.ArrayLike,
    T_previous: npt.ArrayLike | None = None,
    T_tracked: npt.ArrayLike | None = None,
    T_shifted: npt.ArrayLike | None = None,
    T_predicted: npt.ArrayLike | None = None,
) -> list[tuple[str, FloatArray]]:
    """Candidate ``T_init`` (current → reference), most trusted first; ICP's fit decides.

    Without a previous estimate: the PCA frame and, if enabled, its three sign flips. With
    one: it; ``T_shifted`` (it, moved by the centroid's displacement since); and the PCA
    frame and ``T_tracked`` (the PCA frame carried into the reference's convention by the
    last iteration's offset, so it follows the motion) only where their rotation agrees
    with the previous estimate's: a flipped PCA frame is rejected. ``T_predicted`` (the
    previous estimate moved by the step the robot was commanded since) comes first: after a
    whole step the previous estimate is a millimetre off where the sample went, and the
    shifted one follows the centroid but not the turn."""
    p = reference.params
    T_ref = reference.T_oct_sample

    def init(T: npt.ArrayLike) -> FloatArray:
        return T_ref @ invert_T(np.asarray(T, dtype=np.float64))

    T_pca = np.asarray(T_pca, dtype=np.float64)
    if T_previous is None:
        out = [("pca", init(T_pca))]
        if p.flip_candidates:
            for k, axis in enumerate("xyz"):
                flip = np.diag([-1.0, -1.0, -1.0])
                flip[k, k] = 1.0  # 180° about the PCA frame's axis k
                out.append((f"pca-flip-{axis}", init(T_pca @ make_T(flip))))
        return out
    T_prev = np.asarray(T_previous, dtype=np.float64)
    out = []
    # Most trusted first (a tie in fit goes to the earlier): those that follow the motion.
    if T_predicted is not None:
        out.append(("predicted", init(T_predicted)))
    if T_tracked is not None and disagreement(T_tracked, T_prev)[0] <= p.max_init_disagreement_deg:
        out.append(("pca-tracked", init(T_tracked)))
    if T_shifted is not None:
        out.append(("previous-shifted", init(T_shifted)))
    if disagreement(T_pca, T_prev)[0] <= p.max_init_disagreement_deg:
        out.append(("pca", init(T_pca)))
    out.append(("previous", init(T_prev)))
    # Near the goal they all coincide: one ICP run is enough for those that do.
    distinct: list[tuple[str, FloatArray]] = []
    for name, T in out:
        if all(_apart(T, other) for _, other in distinct):
            distinct.append((name, T))
    return distinct


def global_init(reference: ReferenceModel, source: SourceClouds) -> FloatArray:
    """``T_ref_cur`` from FPFH features matched by RANSAC on the coarse clouds (Open3D's
    global registration, seeded: the same clouds give the same start): independent of the
    PCA frame, for a first estimate whose PCA start fitted badly. ~0.1 s on the half
    preset."""
    p = reference.params
    o3d.utility.random.seed(0)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=p.fpfh_radius_mm, max_nn=100)
    clouds = []
    for pc in (source.coarse, reference.cloud_coarse):
        pc = o3d.geometry.PointCloud(pc)
        if not pc.has_normals():
            pc = _with_normals(pc, p)
        pc.orient_normals_to_align_with_direction(np.array([0.0, 0.0, -1.0]))  # the beam's
        features = _reg.compute_fpfh_feature(pc, search)  # type: ignore[call-arg]  # Open3D's stub drops indices' default (none: all points)
        clouds.append((pc, features))
    (src, f_src), (dst, f_dst) = clouds
    distance_mm = 2.0 * p.voxel_mm
    with one_thread():  # seeded and on one thread: the same start (``o3d_threads``)
        result = _reg.registration_ransac_based_on_feature_matching(
            src,
            dst,
            f_src,
            f_dst,
            True,
            distance_mm,
            _reg.TransformationEstimationPointToPoint(False),
            3,
            [
                _reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                _reg.CorrespondenceCheckerBasedOnDistance(distance_mm),
            ],
            _reg.RANSACConvergenceCriteria(100000, 0.999),
        )
    return np.asarray(result.transformation, dtype=np.float64)


def _apart(T_a: FloatArray, T_b: FloatArray) -> bool:
    """Two initialisations that ICP could take to different minima (0.2°, 10 µm apart)."""
    angle, dist = disagreement(T_a, T_b)
    return angle > 0.2 or dist > 0.01


def _same_basin(T_init: FloatArray, T_done: FloatArray, params: IcpParams) -> bool:
    angle_deg, dist_mm = disagreement(T_init, T_done)
    return angle_deg <= params.same_basin_deg and dist_mm <= params.same_basin_mm


def _better(a: IcpResult, b: IcpResult) -> bool:
    """a fits better than b: clearly more matched points, else a smaller residual."""
    if abs(a.fitness - b.fitness) > 0.02:
        return a.fitness > b.fitness
    return a.inlier_rmse_mm < b.inlier_rmse_mm


def refine_pose(
    reference: ReferenceModel,
    points_mm: npt.ArrayLike,
    *,
    T_pca: npt.ArrayLike,
    T_previous: npt.ArrayLike | None = None,
    T_tracked: npt.ArrayLike | None = None,
    T_shifted: npt.ArrayLike | None = None,
    T_predicted: npt.ArrayLike | None = None,
) -> tuple[FloatArray, IcpResult]:
    """The current pose ``T_oct_sample`` by ICP onto the reference, from the best of the
    initialisations (see ``initialisations``) after the coarse scales; also the winning
    ICP result."""
    source = SourceClouds.of(points_mm, reference.params)
    candidates = initialisations(
        reference,
        T_pca=T_pca,
        T_previous=T_previous,
        T_tracked=T_tracked,
        T_shifted=T_shifted,
        T_predicted=T_predicted,
    )
    p = reference.params
    coarse: dict[str, IcpResult] = {}
    if p.fast and T_previous is not None:
        quick = _fine_first(reference, source, candidates, coarse)
        if quick is not None:
            if p.scale_fit:
                quick = with_scale(reference, source, quick)
            return invert_T(quick.T_ref_cur) @ reference.T_oct_sample, quick
    best: IcpResult | None = None
    done: list[FloatArray] = []
    for name, T_init in candidates:
        res = coarse.get(name)
        if res is None:
            if p.fast and any(_same_basin(T_init, T, p) for T in done):
                continue  # it would land where an earlier one did (the first wins such a tie)
            res = register(reference, source, T_init=T_init, init=name, scales="coarse")
        done.append(res.T_ref_cur)
        if best is None or _better(res, best):
            best = res
    assert best is not None
    final = register(reference, source, T_init=best.T_ref_cur, init=best.init, scales="fine")
    runs = len(done)
    if T_previous is None and final.fitness < reference.params.min_init_fitness:
        T_global = global_init(reference, source)
        res = register(reference, source, T_init=T_global, init="global", scales="coarse")
        res = register(reference, source, T_init=res.T_ref_cur, init=res.init, scales="fine")
        if _better(res, final):
            final = res
        candidates = [*candidates, ("global", T_global)]
        runs += 1
    final = dataclasses.replace(final, candidates=len(candidates), candidates_run=runs)
    if reference.params.scale_fit:
        final = with_scale(reference, source, final)
    return invert_T(final.T_ref_cur) @ reference.T_oct_sample, final


def _fine_first(
    reference: ReferenceModel,
    source: SourceClouds,
    candidates: list[tuple[str, FloatArray]],
    coarse: dict[str, IcpResult],
) -> IcpResult | None:
    """The steady state's shortcut (``fine_first_*``): the finest scale straight from the
    first candidate, kept if it moved little and each other candidate either starts within
    ``same_basin_*`` of where it ended or, through the coarse scales, ends within
    ``same_end_*`` of it. None otherwise: the usual comparison then reuses the coarse
    results left in ``coarse``. (From the first only: started elsewhere, say the shifted
    previous estimate where a coarse scan's tracked PCA frame is 1-3° off, the finest scale
    can end at a neighbouring minimum, 0.01° from the full path's on a coarse scan.)"""
    p = reference.params
    name, T_first = candidates[0]
    start_mm = reference.start_residual_mm(apply_T(T_first, np.asarray(source.coarse.points)))
    if start_mm > p.fine_first_max_residual_mm:
        return None  # too far off for the finest scale alone: spare the attempt
    res = register(reference, source, T_init=T_first, init=name, scales="fine")
    angle_deg, moved_mm = disagreement(T_first, res.T_ref_cur)
    if res.fitness <= 0.0 or angle_deg > p.fine_first_deg or moved_mm > p.fine_first_mm:
        return None
    for other, T_init in candidates[1:]:
        if _same_basin(T_init, res.T_ref_cur, p):
            continue
        coarse[other] = register(reference, source, T_init=T_init, init=other, scales="coarse")
        angle_deg, moved_mm = disagreement(coarse[other].T_ref_cur, res.T_ref_cur)
        if angle_deg > p.same_end_deg or moved_mm > p.same_end_mm:
            return None  # another minimum: all of them compared as usual
    return dataclasses.replace(res, candidates=len(candidates), candidates_run=len(coarse))
