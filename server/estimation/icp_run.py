"""The ICP runs behind ``icp.register``: a scale's Open3D call (or its numba kernel onto the
reference's lattice, ``fast.icp_fine``) with Tukey's k by its rule (``icp_tukey``), the
finest scale stopped once periodic (``_periodic``, ``IcpParams.cycle_chunk``), the coarse
scales once they no longer move the pose (``icp_stepped``); and ``disagreement``, how far
apart two poses are."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import open3d as o3d

from server.estimation.fast.icp_fine import LatticeTarget
from server.estimation.icp_params import IcpParams
from server.estimation.icp_tukey import Tukey, sigma_k, tukey_rule
from server.estimation.o3d_threads import one_thread
from server.geometry.transforms import FloatArray, apply_T

_reg = o3d.pipelines.registration


def disagreement(T_a: npt.ArrayLike, T_b: npt.ArrayLike) -> tuple[float, float]:
    """(rotation angle in degrees, translation distance in mm) between two poses."""
    A = np.asarray(T_a, dtype=np.float64)
    B = np.asarray(T_b, dtype=np.float64)
    # |θu| of A^T B in closed form: its skew part is 2 sin θ u, its trace 1 + 2 cos θ (exact
    # at small angles, unlike an arccos; scipy's Rotation was ~0.2 ms a call, ~10 a pose).
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (A[:3, :3].T @ B[:3, :3]).tolist()
    s = math.sqrt((r21 - r12) ** 2 + (r02 - r20) ** 2 + (r10 - r01) ** 2)
    angle = math.degrees(math.atan2(s, r00 + r11 + r22 - 1.0))
    return angle, float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


Target = o3d.geometry.PointCloud | LatticeTarget
"""An ICP target: an Open3D cloud with normals, or the grid-indexed reference (``icp_fine``)."""


def icp_scales(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    stages: list[tuple[float, int]],
    params: IcpParams,
) -> tuple[FloatArray, float, float]:
    fitness = rmse = 0.0
    for dist, iters in stages:
        rule = tukey_rule(len(source.points), dist, params)
        if params.fast and params.cycle_chunk > 0:
            T_new, fitness, rmse = _periodic(target, source, T, dist, iters, rule, params)
        else:
            T_new, fitness, rmse, _ = icp_call(target, source, T, dist, iters, rule, params)
        if fitness <= 0.0:  # no match left: it diverged; keep the last sane transform
            break
        T = T_new
    return T, fitness, rmse


def icp_call(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    dist: float,
    iters: int,
    tukey: Tukey,
    params: IcpParams,
) -> tuple[FloatArray, float, float, float]:
    """One Open3D call (or its kernel onto a ``LatticeTarget``) with Tukey's k by ``tukey``:
    ``iters`` iterations at most, or until the fitness and the residual stop changing (by
    1e-9); also the k it took."""
    P = np.asarray(source.points)
    if isinstance(target, LatticeTarget):
        return target.register(
            P,
            T,
            dist_mm=dist,
            iterations=iters,
            tukey_k=tukey.k,
            k_sigmas=tukey.sigmas,
            k_floor=tukey.floor,
            k_stride=tukey.stride,
        )
    k = tukey.k if tukey.sigmas <= 0.0 else sigma_k(target, apply_T(T, P), tukey, dist)
    estimation = _reg.TransformationEstimationPointToPlane(_reg.TukeyLoss(k=k))
    criteria = _reg.ICPConvergenceCriteria(
        relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=iters
    )
    with one_thread():  # the same clouds, the same pose (``o3d_threads``)
        res = _reg.registration_icp(source, target, dist, T, estimation, criteria)
    T_new = np.asarray(res.transformation, dtype=np.float64).copy()
    return T_new, float(res.fitness), float(res.inlier_rmse), k


def _periodic(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    dist: float,
    iters: int,
    tukey: Tukey,
    params: IcpParams,
) -> tuple[FloatArray, float, float]:
    """``icp_call``'s result in fewer iterations where the scale ends periodic (``cycle_chunk``):
    ICP's state is its transform alone, so once ``cycle_chunk`` more iterations bring it
    back to where it was (and its fitness and residual), it cycles with a period dividing
    that, and the transform after ``iters`` is the one it has at any iteration a multiple
    of that chunk before: the first call's length is such that one is. A scale that
    converges stops in the first call, as ``icp_call``, and the second ends where it began."""
    chunk = params.cycle_chunk
    if iters < params.cycle_min_first + chunk:
        return icp_call(target, source, T, dist, iters, tukey, params)[:3]
    first = iters - chunk * ((iters - params.cycle_min_first) // chunk)
    T_a, fitness, rmse, k = icp_call(target, source, T, dist, first, tukey, params)
    fixed = Tukey(k)  # the chunks after the first go on with its k
    done = first
    while done < iters and fitness > 0.0:
        T_b, fit_b, rmse_b, _ = icp_call(target, source, T_a, dist, chunk, fixed, params)
        angle_deg, moved_mm = disagreement(T_a, T_b)
        # Back within 1e-5° and 10 nm: a cycle's return (to rounding), or a fixed point's
        # creep (Open3D's criteria stop on the fitness and the residual, while another call
        # from there still moves the transform by ~1e-6°, decaying).
        back = angle_deg < 1e-5 and moved_mm < 1e-5
        if back and abs(fit_b - fitness) < 1e-9 and abs(rmse_b - rmse) < 1e-9:
            break  # periodic: T_a is the transform after ``iters``
        T_a, fitness, rmse, done = T_b, fit_b, rmse_b, done + chunk
    return T_a, fitness, rmse


def icp_stepped(
    target: o3d.geometry.PointCloud,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    stages: list[tuple[float, int]],
    params: IcpParams,
    *,
    step_deg: float,
    step_mm: float,
) -> tuple[FloatArray, float, float]:
    """``icp_scales``, each scale stopped once a chunk of iterations moves the pose by less than
    the step tolerance: at 1e-9 Open3D's criteria rarely stop a coarse scale, where one
    point flickering in and out of the match distance changes the fitness every iteration
    while the pose has long stopped moving."""
    fitness = rmse = 0.0
    for dist, iters in stages:
        estimation = _reg.TransformationEstimationPointToPlane(
            _reg.TukeyLoss(k=params.tukey_fraction * dist)
        )
        done, chunk = 0, params.step_chunk
        while done < iters:
            n = min(chunk, iters - done)
            chunk *= 2  # few calls where it does not settle (a flipped candidate wanders)
            criteria = _reg.ICPConvergenceCriteria(
                relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=n
            )
            with one_thread():  # (``o3d_threads``)
                res = _reg.registration_icp(source, target, dist, T, estimation, criteria)
            fitness, rmse = float(res.fitness), float(res.inlier_rmse)
            if fitness <= 0.0:  # diverged: keep the last sane transform (as ``icp_scales``)
                return T, fitness, rmse
            T_new = np.asarray(res.transformation, dtype=np.float64).copy()
            angle_deg, moved_mm = disagreement(T, T_new)
            T, done = T_new, done + n
            if angle_deg < step_deg and moved_mm < step_mm:
                break
    return T, fitness, rmse
