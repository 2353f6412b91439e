"""How well a registered cloud pins its pose down (issue 21, point 2: each estimate carries its
uncertainty): the point-to-plane information matrix of the final match and its residuals.

For the points matched on the reference surface (within the match check's distance), each
residual r_i = (x_i − q_i)·n_i is linear in a small rigid correction (δt, δω) of the cloud
about the sample's origin o: r_i + n_i·δt + ((x_i − o) × n_i)·δω. With J_i = [n_i, (x_i − o) ×
n_i], the information is H = Σ J_iᵀ J_i and, for independent residuals of variance
σ² = Σ r_i² / (N − 6), the covariance σ² H⁻¹. The residuals are not independent: neighbouring
A-scans share the reference's sampling and the surface's shape errors, so the covariance is
inflated by ``INFLATION`` (measured: the predicted std against the scatter of a static
sample's estimates over independent scans, ``tests/estimation/test_artefact_defences.py``).
The std is expressed in the ``oct`` frame, per axis: translation of the sample frame's origin
(mm) and rotation (θu, deg) as ``pose_error`` measures them.

Only for ``pca+icp``: a PCA frame is not the minimiser of these residuals; its error comes
from what the segmentation keeps (28 µm and 2° of scatter where ICP's is 1 µm and 0.02°), of
which the residuals say nothing.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray, invert_T, make_T, pose_errors

__all__ = [
    "CELL_MM",
    "INFLATION",
    "VIBRATION_FLOOR_MM",
    "error_covariance",
    "points_rms_std_mm",
    "pose_covariance",
    "pose_std",
    "pose_uncertainty",
]

#: The information matrix's std times this is the estimate's rotation std: measured at
#: ``rig`` realism, half preset, 10 scans of a still sample, the scatter against the truth
#: over the predicted std was 1.0-3.8 (fly, ant) and 0.5-0.7 (branch, whose bent cylinder
#: the residuals constrain less than its ends do) per axis; 1.4 puts the fly's and the
#: ant's norms within a factor 2 (1.96 and 1.04) and overstates the branch's by 2.4.
INFLATION = 1.4
#: Added in quadrature to each translation std: the rig's vibration between acquisitions,
#: which moves the whole view and which no residual shows (a still sample's translation
#: scattered by 0.2-0.36 µm per axis where the information matrix gave 0.01-0.07 µm for the
#: fly; the simulator's ``rig`` realism draws 0.3 µm rms per axis, ``realism.py``). A real
#: table's: measure it with ``octservo bench pose`` on a still sample.
VIBRATION_FLOOR_MM = 0.0003
#: The lateral cells over which the residuals' correlation is measured (mm).
CELL_MM = 0.2


def _design_effect(X: FloatArray, r: FloatArray) -> float:
    """How much more the residuals' mean scatters than independent ones would: the variance
    of their means over lateral cells of ``CELL_MM``, times the points per cell, over their
    variance (1: independent; k: correlated over k points). At least 1."""
    cell = np.floor(X[:, :2] / CELL_MM).astype(np.int64)
    key = cell[:, 0] * 1_000_003 + cell[:, 1]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=r - r.mean())
    var = float(np.var(r))
    if var <= 0.0 or len(counts) < 6:
        return 1.0
    # Σ_c (Σ_{i in c} r_i)² / N: each cell's sum squared, the cross terms of its points in it.
    return max(1.0, float(np.sum(sums**2)) / len(r) / var)


def pose_covariance(
    X: FloatArray,
    q: FloatArray,
    normals: FloatArray,
    *,
    origin: npt.ArrayLike,
    weights: FloatArray | None = None,
) -> FloatArray | None:
    """(6, 6) the covariance of a small rigid correction (δt mm, δω rad about ``origin``, in
    the reference's frame) of a registration that laid ``X`` on ``q`` with ``normals``, its
    rotation block inflated by ``INFLATION``² (the translation's floor is added where points
    are read: ``pose_std``, ``points_rms_std_mm``). ``weights``: how the fit weighted each
    match (a weighted fit's sandwich, H⁻¹ (Σ w² JᵀJ σ²) H⁻¹); None: equal. None with fewer
    than 12 points or an ill-posed fit."""
    if len(X) < 12:
        return None
    r = np.einsum("ij,ij->i", X - q, normals)
    # A robust sigma, and the points within 3 of it: the match check's 50 µm takes in parts
    # the fit does not explain (its residuals' rms was 3-10x their robust sigma).
    r0 = float(np.median(r))
    sigma = 1.4826 * float(np.median(np.abs(r - r0)))
    keep = np.abs(r - r0) <= 3.0 * sigma
    if np.count_nonzero(keep) < 12 or sigma <= 0.0:
        return None
    X, normals, r = X[keep], normals[keep], r[keep]
    J = np.hstack([normals, np.cross(X - np.asarray(origin, dtype=np.float64), normals)])
    sigma2 = float(np.var(r)) * _design_effect(X, r)
    try:
        if weights is None:
            cov = np.linalg.inv(J.T @ J) * sigma2
        else:
            w = np.asarray(weights, dtype=np.float64)[keep]
            H_inv = np.linalg.inv((J * w[:, None]).T @ J)
            cov = H_inv @ ((J * (w**2)[:, None]).T @ J) @ H_inv * sigma2
    except np.linalg.LinAlgError:
        return None
    if not (math.isfinite(sigma2) and np.all(np.isfinite(cov))):
        return None
    D = np.diag([1.0, 1.0, 1.0, INFLATION, INFLATION, INFLATION])
    return np.asarray(D @ cov @ D)


def points_rms_std_mm(cov: FloatArray, points_mm: npt.ArrayLike, *, origin: npt.ArrayLike) -> float:
    """The rms over ``points_mm`` of the predicted displacement's std (mm) that the pose
    covariance ``cov`` (``pose_covariance``, about ``origin``) gives each point, δp = δt +
    δω × (p − o), with the vibration floor on each axis."""
    P = np.asarray(points_mm, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    J = np.zeros((len(P), 3, 6))
    J[:, :, :3] = np.eye(3)
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    # −[p]×: δω × p = −p × δω.
    J[:, 0, 4], J[:, 0, 5] = z, -y
    J[:, 1, 3], J[:, 1, 5] = -z, x
    J[:, 2, 3], J[:, 2, 4] = y, -x
    var = np.einsum("nij,jk,nik->n", J, cov, J) + 3.0 * VIBRATION_FLOOR_MM**2
    return float(np.sqrt(np.mean(np.maximum(var, 0.0))))


def pose_std(
    X: FloatArray,
    q: FloatArray,
    normals: FloatArray,
    *,
    origin: npt.ArrayLike,
    R_oct_ref: npt.ArrayLike,
) -> FloatArray | None:
    """(6,) the per-axis std (mm x3, deg x3) of a registration that laid ``X`` (n, 3, the
    reference's frame) on the reference points ``q`` with ``normals``; ``origin``: the
    sample frame's origin there; ``R_oct_ref``: the rotation from there to the current
    ``oct`` frame. None with fewer than 12 points or an ill-posed fit."""
    cov = pose_covariance(X, q, normals, origin=origin)
    return None if cov is None else _std_of(cov, R_oct_ref)


def _std_of(cov: FloatArray, R_oct_ref: npt.ArrayLike) -> FloatArray | None:
    R = np.asarray(R_oct_ref, dtype=np.float64)
    t = np.sqrt(np.maximum(np.diag(R @ cov[:3, :3] @ R.T), 0.0) + VIBRATION_FLOOR_MM**2)
    w = np.sqrt(np.maximum(np.diag(R @ cov[3:, 3:] @ R.T), 0.0))
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(w))):
        return None
    return np.concatenate([t, np.degrees(w)])


def pose_uncertainty(
    X: FloatArray,
    q: FloatArray,
    normals: FloatArray,
    *,
    origin: npt.ArrayLike,
    T_oct_ref: npt.ArrayLike,
    T_oct_cur: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray] | None:
    """``pose_std`` (6,) and the whole covariance (6, 6) of the estimate ``T_oct_cur``'s
    ``pose_error`` from ``T_oct_ref`` (mm, deg; ``error_covariance``): its off-diagonal
    terms tell how a loosely held DoF (a core's roll) lies across the axes, which each
    axis's std alone spreads over the parts beside it. None as ``pose_std``."""
    cov = pose_covariance(X, q, normals, origin=origin)
    if cov is None:
        return None
    T_ref = np.asarray(T_oct_ref, dtype=np.float64)
    T_cur = np.asarray(T_oct_cur, dtype=np.float64)
    std = _std_of(cov, (T_cur @ invert_T(T_ref))[:3, :3])
    full = error_covariance(cov, origin=origin, T_oct_ref=T_ref, T_oct_cur=T_cur)
    if std is None or not np.all(np.isfinite(full)):
        return None
    return std, full


def error_covariance(
    cov: FloatArray,
    *,
    origin: npt.ArrayLike,
    T_oct_ref: FloatArray,
    T_oct_cur: FloatArray,
) -> FloatArray:
    """(6, 6) ``cov`` (``pose_covariance``: a correction (δt mm, δω rad) about ``origin`` of
    the cloud in the reference's frame) carried to ``pose_error(T_oct_ref, T_oct_cur)``'s
    units (mm x3, deg x3, oct frame) through its Jacobian (central differences), with the
    vibration floor on each translation."""
    o = np.asarray(origin, dtype=np.float64)
    steps = (1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6)  # mm, rad
    moved = []
    # ``T_oct_cur @ invert_T(T_oct_ref) @ …`` groups from the left: its first product, the
    # same for every step, taken once (the same numbers).
    T_cur_ref = T_oct_cur @ invert_T(T_oct_ref)
    for k, h in enumerate(steps):
        for sign in (1.0, -1.0):
            d = np.zeros(6)
            d[k] = sign * h
            R = _rotation(d[3:])
            D = make_T(R, o + d[:3] - R @ o)
            # The cloud moved by D in the reference's frame is the estimate changed thus.
            moved.append(T_cur_ref @ invert_T(D) @ T_oct_ref)
    e = pose_errors(T_oct_ref, np.array(moved))  # (+h, -h) for each k in turn
    G = np.zeros((6, 6))
    for k, h in enumerate(steps):
        G[:, k] = (e[2 * k] - e[2 * k + 1]) / (2.0 * h)
    out = G @ cov @ G.T
    out[:3, :3] += np.eye(3) * VIBRATION_FLOOR_MM**2
    return np.asarray(out)


def _rotation(w: FloatArray) -> FloatArray:
    """The rotation matrix of the rotation vector ``w`` (rad), Rodrigues."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
