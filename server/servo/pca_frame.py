"""``pca``'s frame error that repeats from scan to scan at one pose (issue 23, point 2): the part
of the paper's estimate no scatter shows, about the axes its sample's shape holds weakly.

A PCA frame's axes are the eigenvectors of the cloud's covariance C (eigenvalues λ1 ≥ λ2 ≥
λ3). A perturbation δC turns axis e_i toward e_j by δC_ij / (λ_i − λ_j) (first-order
eigenvector perturbation): the rotation about e_k, k the third axis, is ill-conditioned where
its pair's eigenvalues lie close. Its δC here is what each point's depth gets wrong the same
way at every scan at one pose and another way at another: where the lateral grid falls on
the sample's steep sides and half-seen outline (set by the pose, not the scan's noise). With
that error ε along the beam b (unit, in the frame's axes) of std σ_ε per point, over N points
δC_ij = Σ ε (q_i b_j + b_i q_j) / N, of variance σ_ε² (λ_i b_j² + λ_j b_i²) / N, so that

    σ_k = σ_ε √((λ_i b_j² + λ_j b_i²) / N) / (λ_i − λ_j).

For a flat-lying sample (b ≈ e3) the roll about its long axis e1 goes with √λ2 / (λ2 − λ3):
an elongated sample's (the ant's: λ ≈ 0.50, 0.029, 0.004 mm² at the full preset) is 2.1x a
branch's and 3.6x a fly's (their reference clouds, both presets); the turn about the beam
(k = 3) has no such part (its in-plane error, the rim's, is ``trace_bound.UNSEEN_BIAS``). The
reference's frame carries one such draw and the job's end another: the bound adds the 95 %
radius of their difference (variances 2 σ_k²) to its scatter's in quadrature
(``bound.end_bound``'s ``repeat_deg2``), from the reference's cloud (the end's is the same
sample at about the same pose; ``servo.ending``).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray

__all__ = ["PCA_DEPTH_ERROR_MM", "cloud_repeat_deg2", "frame_repeat_deg2", "frame_std_deg"]

#: σ_ε: the per-point depth error of a ``pca`` cloud that repeats at one pose and changes with
#: it (mm). Measured at ``rig`` realism, each sample put 12 times at random within ±30 µm and
#: ±0.5° per axis of its paper trial's reference pose: the rms of its frame's error against
#: the truth (the reference's draw against each pose's) about e1 over √2 ``frame_std_deg``'s
#: √(…)/(λ_i − λ_j) read 25-35 µm on the ants (tests 8, 9), 25-37 µm on the branch (1, 2),
#: 21 and 13 µm on the fly and the degraded fly (4, 10) at the full preset, 27, 34 and 9 µm
#: (ant, branch, fly) at the half; about e2 9-37 µm but the flies' 78-112 µm and the half
#: ant's 74 µm (there the frame turns about its short axis for what is no depth:
#: ``trace_bound.UNSEEN_BIAS``'s 0.52° covers it, every such bound held). Upper figures: each rms
#: holds the scans' own noise too, which their scatter shows (the ant's four scans at one
#: pose scattered 0.03-0.07° about e1 where the means of three poses lay −0.20 to +0.44°:
#: a draw per pose, not per scan).
PCA_DEPTH_ERROR_MM = 0.04
#: One axis's std at most (deg): a near tie of two eigenvalues sets no finite figure (the
#: bound is then beyond any tolerance: no ``settled``).
MAX_STD_DEG = 30.0
_PAIRS = ((1, 2), (0, 2), (0, 1))  # the axes whose mixing turns the frame about e1, e2, e3


def frame_std_deg(
    eigenvalues_mm2: npt.ArrayLike,
    *,
    n_points: int,
    beam: npt.ArrayLike,
    depth_error_mm: float = PCA_DEPTH_ERROR_MM,
) -> FloatArray | None:
    """(3,) σ_k (deg): the std of one PCA frame's rotation about each of its axes from a depth
    error of ``depth_error_mm`` per point that repeats at one pose (see the module), for a
    cloud of ``n_points`` with covariance eigenvalues ``eigenvalues_mm2`` (decreasing) and the
    beam ``beam`` in the frame's axes. None where the cloud gives no frame."""
    lam = np.asarray(eigenvalues_mm2, dtype=np.float64)
    b = np.asarray(beam, dtype=np.float64)
    if lam.shape != (3,) or not np.all(np.isfinite(lam)) or n_points < 4:
        return None
    b = b / max(float(np.linalg.norm(b)), 1e-300)
    out = np.empty(3)
    for k, (i, j) in enumerate(_PAIRS):
        gap = abs(float(lam[i] - lam[j]))
        spread = math.sqrt(max(float(lam[i] * b[j] ** 2 + lam[j] * b[i] ** 2), 0.0) / n_points)
        rad = depth_error_mm * spread / gap if gap > 0.0 else math.inf
        out[k] = min(math.degrees(rad), MAX_STD_DEG)
    return out


def frame_repeat_deg2(
    eigenvalues_mm2: npt.ArrayLike,
    *,
    n_points: int,
    R_oct_frame: npt.ArrayLike,
    depth_error_mm: float = PCA_DEPTH_ERROR_MM,
) -> FloatArray | None:
    """(3,) the variances (deg²) of the difference of two such draws, the reference's frame's
    and the job's end's, about the frame's axes (the oct beam, z, taken into the frame of
    rotation ``R_oct_frame``): what ``bound.end_bound`` adds as ``repeat_deg2``."""
    R = np.asarray(R_oct_frame, dtype=np.float64)
    std = frame_std_deg(
        eigenvalues_mm2,
        n_points=n_points,
        beam=R.T @ np.array([0.0, 0.0, 1.0]),
        depth_error_mm=depth_error_mm,
    )
    return None if std is None else 2.0 * std**2


def cloud_repeat_deg2(
    points_mm: npt.ArrayLike, *, depth_error_mm: float = PCA_DEPTH_ERROR_MM
) -> FloatArray | None:
    """``frame_repeat_deg2`` of the (n, 3) cloud ``points_mm`` (oct frame): its covariance's
    eigenvalues and eigenvectors (the frame's axes up to their signs, which no σ² depends
    on). None under 4 points."""
    P = np.asarray(points_mm, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 4:
        return None
    lam, V = np.linalg.eigh(np.cov(P.T))
    return frame_repeat_deg2(
        lam[::-1], n_points=len(P), R_oct_frame=V[:, ::-1], depth_error_mm=depth_error_mm
    )
