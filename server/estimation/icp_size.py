"""The size fits after the rigid ICP result (issue 9, issue 24 point 3): ``with_scale`` (the
trimmed similarity fit, ``icp_scale``) or, where the view tells a size per axis,
``with_anisotropy`` (``icp_aniso``); where the view tells a size or a layer, the finest rigid
scale again on the current cloud corrected by it; then the residual map's smooth part
(``deformation``). ``icp_pose.refine_pose`` calls it on its rigid result.

Tried in issue 27 and taken back: the similarity fit and the residual map at the rigid pose
begun on the pool's other thread beside the anisotropic fit (the same estimate to the bit).
The main thread's CPU fell by ~3 ms an estimate, the stage's wall time did not (the bench's
full preset on the shared 2-core machine, quiet: ICP 12.5-12.8 ms before, 12.8-13.4 after;
alternating in one process at load 4-5: 30.0 ms without, 31.7 with): the numpy between the
kernels holds the GIL, and a hand-off waits for a core. Tried again in session 11 with the
similarity fit's later iterations alone beside (one numba call holding no GIL, its first
iteration before the anisotropic fit on the caller's thread; the same estimates to the bit):
the main thread's CPU fell by 0.8-1.0 ms, ``with_scale``'s wall did not (alternating in one
process at load 4-6: 4.37 -> 4.58 ms with OpenBLAS on one thread, 4.47 -> 5.04 without; the
ICP stage 11.87 -> 11.81, 14.35 -> 16.15): the other core is seldom free on this machine
(notes s11/pipe-icp3, its patch there).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

from server.estimation.deformation import with_deformation
from server.estimation.icp import IcpResult, ReferenceModel, SourceClouds
from server.estimation.icp_aniso import fit_anisotropic
from server.estimation.icp_run import icp_scales
from server.estimation.icp_scale import ScaleFit, fit_similarity, matched_fraction
from server.geometry.transforms import FloatArray, apply_T, make_T


def with_scale(reference: ReferenceModel, source: SourceClouds, rigid: IcpResult) -> IcpResult:
    """The rigid result refined for a size change: the trimmed similarity fit on the coarse
    clouds (all of them: the steep ends and sides carry the size), then, where the view can
    tell a size, the finest rigid scale again on the current cloud scaled by it about its
    matched material's centroid (which that scaling leaves in place, so the rigid result is
    the pose of that material). Also its size change, overlap and the share of the
    reference's core matched after it. With ``ScaleFitParams.anisotropic``, the size per axis
    (``with_anisotropy``)."""
    p = reference.params
    sp = p.scale
    if sp.anisotropic and (res := with_anisotropy(reference, source, rigid)) is not None:
        return with_deformation(reference, source, res)
    fit, matched = _similarity(reference, source, rigid)
    T, fitness, rmse, S = rigid.T_ref_cur, rigid.fitness, rigid.inlier_rmse_mm, np.eye(4)
    measurable = fit.scale_observable and matched >= sp.min_matched_for_scale
    layer = fit.offset_observable and matched >= sp.min_matched_for_scale
    scaled_by = (
        fit.scale if measurable and abs(fit.scale - 1.0) > sp.min_applied_scale_change else 1.0
    )
    offset_mm = fit.offset_mm if layer and abs(fit.offset_mm) > sp.min_applied_offset_mm else 0.0
    if scaled_by != 1.0 or offset_mm != 0.0:
        c = fit.matched_centroid_mm
        X0 = np.asarray(source.fine.points)
        X = c + scaled_by * (X0 - c)
        if offset_mm != 0.0:  # each point put back out along the surface it lies beneath
            X = X + offset_mm * _reference_normals(reference, fit, X0)
        # x_ref = s R x + t = R (c + s (x - c)) + t - R (1 - s) c: the rigid start for it.
        T0 = fit.T_similarity.copy()
        T0[:3, :3] /= fit.scale
        T0[:3, 3] -= T0[:3, :3] @ ((1.0 - fit.scale) * c)
        fine = _finest_again(reference, X, T0)
        if fine is not None:
            T, fitness, rmse = fine
            S = make_T(scaled_by * np.eye(3), (1.0 - scaled_by) * c)
    res = dataclasses.replace(
        rigid,
        T_ref_cur=T,
        fitness=fitness,
        inlier_rmse_mm=rmse,
        T_fit_ref_cur=T @ S,
        scale_change_pct=fit.scale_change_pct if measurable else None,
        surface_offset_um=1000.0 * fit.offset_mm if layer else None,
        surface_offset_std_um=(
            1000.0 * fit.offset_std_mm if layer and np.isfinite(fit.offset_std_mm) else None
        ),
        overlap_fraction=fit.overlap_fraction,
        matched_reference_fraction=matched,
    )
    return with_deformation(reference, source, res)


def _similarity(
    reference: ReferenceModel, source: SourceClouds, rigid: IcpResult
) -> tuple[ScaleFit, float]:
    """The similarity fit from the rigid result, and the share of the reference's core it
    matches."""
    p = reference.params
    X = np.asarray(source.coarse.points)
    fit = fit_similarity(
        np.asarray(reference.cloud_coarse.points),
        np.asarray(reference.cloud_coarse.normals),
        reference.coarse_index,
        X,
        T_init=rigid.T_ref_cur,
        params=p.scale,
        fast=p.fast,
    )
    matched = matched_fraction(
        reference.core_found_mm,
        apply_T(fit.T_similarity, X),
        match_distance_mm=p.scale.match_distance_mm,
    )
    return fit, matched


def with_anisotropy(
    reference: ReferenceModel, source: SourceClouds, rigid: IcpResult
) -> IcpResult | None:
    """``with_scale`` with a size per axis of the reference's sample frame (``icp_aniso``),
    measured on a cut sample too (on what still matches, while ``min_matched_for_cut_scale``
    of the reference is found again); then the finest rigid scale again on the current cloud
    corrected by it about its matched material's centroid. None where the view tells no axis
    on its own and the sample is whole (``min_matched_for_scale``): the similarity fit's, as
    before (its rules were tuned on such views, the branch's; the deformed branch read +4.2 %
    by the affine fit's isotropic scale and ended 39 µm off at the half preset, where main's
    similarity fit ended 38 µm off the same day)."""
    p = reference.params
    # A shape with a free roll: one scale only (``ReferenceModel.size_per_axis``). The standing
    # cores' thickness read +4-11 % on unchanged put-backs rolled 8-20° from their reference
    # (half grid, ``rig``), and the axis e3 lies ~13° off the core's own, so that strain tilted
    # the top disk by 0.15-0.35° (rigid alone: 0.02-0.03°).
    sp = p.scale if reference.size_per_axis else dataclasses.replace(p.scale, anisotropic=False)
    X_coarse = np.asarray(source.coarse.points)
    # No normal test: on the simulator's cut fly and slab (half preset, rig) it moved nothing
    # (the trimming drops the cut face already), and the current cloud's normals cost ~1/3
    # of the fit's time.
    fit = fit_anisotropic(
        np.asarray(reference.cloud_coarse.points),
        np.asarray(reference.cloud_coarse.normals),
        reference.coarse_index,
        X_coarse,
        source_normals=None,
        axes=reference.T_oct_sample[:3, :3],
        T_init=rigid.T_ref_cur,
        params=sp,
        fast=p.fast,
    )
    matched = matched_fraction(
        reference.core_found_mm,
        apply_T(fit.T_affine, X_coarse),
        match_distance_mm=sp.match_distance_mm,
    )
    whole = matched >= sp.min_matched_for_scale
    spread_pct = float(np.ptp(fit.axis_change_pct))
    if whole and (not any(fit.axis_told) or spread_pct < sp.min_anisotropy_pct):
        return None
    dense = len(X_coarse) >= sp.min_points_for_cut_scale
    enough = matched >= sp.min_matched_for_cut_scale and (whole or dense)
    measurable, layer = fit.scale_observable and enough, fit.offset_observable and enough
    T, fitness, rmse, S = rigid.T_ref_cur, rigid.fitness, rigid.inlier_rmse_mm, np.eye(4)
    scaled = measurable and bool(
        np.max(np.abs(fit.strain - np.eye(3))) > sp.min_applied_scale_change
    )
    offset_mm = fit.offset_mm if layer and abs(fit.offset_mm) > sp.min_applied_offset_mm else 0.0
    if scaled or offset_mm != 0.0:
        c = fit.matched_centroid_mm
        R = fit.T_ref_cur[:3, :3]
        # x_ref = S R x + t = R (c + Rᵀ S R (x − c)) + (c_ref − R c): the rigid start for it.
        A = R.T @ fit.strain @ R if scaled else np.eye(3)
        X0 = np.asarray(source.fine.points)
        X = c + (X0 - c) @ A.T
        if offset_mm != 0.0:  # each point put back out along the surface it lies beneath
            X = X + offset_mm * _normals_at(reference, fit.T_affine, X0)
        fine = _finest_again(reference, X, fit.T_ref_cur)
        if fine is not None:
            T, fitness, rmse = fine
            S = make_T(A, c - A @ c)
    return dataclasses.replace(
        rigid,
        T_ref_cur=T,
        fitness=fitness,
        inlier_rmse_mm=rmse,
        T_fit_ref_cur=T @ S,
        scale_change_pct=fit.scale_change_pct if measurable else None,
        scale_change_axes_pct=_three(fit.axis_change_pct) if measurable else None,
        scale_held=fit.held_words() if measurable else None,
        surface_offset_um=1000.0 * fit.offset_mm if layer else None,
        overlap_fraction=fit.overlap_fraction,
        matched_reference_fraction=matched,
    )


def _finest_again(
    reference: ReferenceModel, X_mm: FloatArray, T_start: FloatArray
) -> tuple[FloatArray, float, float] | None:
    """The finest rigid scale again on the current cloud ``X_mm`` corrected by a size fit,
    from ``T_start``: (T_ref_cur, fitness, rmse), or None where it matched nothing."""
    p = reference.params
    corrected = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X_mm))
    stage = [(p.max_correspondence_mm[-1], p.max_iterations[-1])]
    T_fine, f_fine, r_fine = icp_scales(reference.fine_target, corrected, T_start, stage, p)
    return (T_fine, f_fine, r_fine) if f_fine > 0.0 else None


def _three(v: FloatArray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _normals_at(reference: ReferenceModel, T_affine: FloatArray, X: FloatArray) -> FloatArray:
    """(n, 3) for each current point, the unit normal of the reference surface where the
    affine fit puts it, in the current frame (zero where nothing of the reference is near)."""
    sp = reference.params.scale
    d, j = reference.coarse_index.query(
        apply_T(T_affine, X), k=1, distance_upper_bound=sp.final_distance_mm
    )
    near = np.isfinite(d)
    out = np.zeros_like(X)
    U, _, Vt = np.linalg.svd(T_affine[:3, :3])
    out[near] = np.asarray(reference.cloud_coarse.normals)[j[near]] @ (U @ Vt)
    return out


def _reference_normals(reference: ReferenceModel, fit: ScaleFit, X: FloatArray) -> FloatArray:
    """(n, 3) for each current point (oct frame, now), the unit normal of the reference
    surface where the similarity fit puts it, in the current frame: the direction in which
    a lost surface layer is put back (zero where nothing of the reference is near)."""
    sp = reference.params.scale
    Y = apply_T(fit.T_similarity, X)
    d, j = reference.coarse_index.query(Y, k=1, distance_upper_bound=sp.final_distance_mm)
    near = np.isfinite(d)
    N_ref = np.asarray(reference.cloud_coarse.normals)
    out = np.zeros_like(X)
    R = fit.T_similarity[:3, :3] / fit.scale
    out[near] = N_ref[j[near]] @ R  # R^T n, row-wise
    return out
