"""PCA pose of a surface point cloud (paper, eqs. 1-8), with a deterministic object frame.

The raw eigenvectors are defined only up to sign and order. A servo needs the same object
frame every time, so: axes by decreasing eigenvalue; each of the first two axes points to
the side where the points' third central moment (skewness) is positive; where that moment
is too small to trust, the sign closest to a given reference frame wins; the third axis is
the cross product of the first two (right-handed).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray, make_T

#: Consecutive-eigenvalue ratio under which two axes count as a near tie (unobservable).
DEFAULT_MIN_EIGEN_RATIO = 1.05
#: |standardised third moment| under which an axis's sign is decided by the reference frame.
#: Conservative: a servo starts within tens of degrees of its reference, where the closest
#: sign is right, while a weak moment can change sign with the view (the ant's does).
DEFAULT_MIN_SKEWNESS = 0.3


@dataclasses.dataclass(frozen=True)
class PcaFrame:
    """Result of PCA on a point cloud."""

    T_oct_sample: FloatArray
    """4x4: rotation = principal axes as columns (right-handed), translation = centroid (mm)."""
    eigenvalues_mm2: FloatArray
    """Covariance eigenvalues (n-1 normalisation), decreasing."""
    skewness: FloatArray
    """Standardised third central moment of the points along each axis (after sign fixing)."""
    sign_from_reference: tuple[bool, bool]
    """Per first two axes: True where the sign came from the reference frame, not the data."""
    n_points: int

    @property
    def eigen_ratios(self) -> FloatArray:
        """(λ1/λ2, λ2/λ3); a ratio near 1 makes the two axes' order and direction unobservable."""
        lam = np.maximum(self.eigenvalues_mm2, 1e-300)
        return np.array([lam[0] / lam[1], lam[1] / lam[2]])

    def degenerate(self, min_ratio: float = DEFAULT_MIN_EIGEN_RATIO) -> bool:
        return bool(np.any(self.eigen_ratios < min_ratio))


def pca_frame(
    points_mm: npt.ArrayLike,
    *,
    R_reference: npt.ArrayLike | None = None,
    min_skewness: float = DEFAULT_MIN_SKEWNESS,
) -> PcaFrame:
    """PCA frame of (n, 3) points (n ≥ 4).

    ``R_reference`` (3x3, optional): the frame to stay closest to when an axis's skewness is
    too small to decide its sign (e.g. the reference biopsy's or the last good estimate)."""
    P = np.asarray(points_mm, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 4:
        raise ValueError(f"PCA needs an (n >= 4, 3) point array, got shape {P.shape}")
    centroid = P.mean(axis=0)  # eq. 1
    Q = P - centroid
    B = (Q.T @ Q) / (len(P) - 1)  # eqs. 2-6
    eigenvalues, V = np.linalg.eigh(B)  # eq. 7, ascending
    order = np.argsort(eigenvalues)[::-1]
    eigenvalues, V = eigenvalues[order], V[:, order]

    proj = Q @ V[:, :2]
    # Cubes as products: numpy's ``**3`` calls pow per element, 0.6 ms of this function's
    # 1.3 on a full scan's cloud (the same moments to an ulp or so; ``**2`` is a product).
    sq = proj * proj
    m2 = np.mean(sq, axis=0)
    skew = np.mean(sq * proj, axis=0) / np.maximum(m2, 1e-300) ** 1.5
    from_ref = [False, False]
    Rref = None if R_reference is None else np.asarray(R_reference, dtype=np.float64)
    for k in range(2):
        if abs(skew[k]) >= min_skewness or Rref is None:
            sign = 1.0 if skew[k] >= 0 else -1.0
        else:
            sign = 1.0 if V[:, k] @ Rref[:, k] >= 0 else -1.0
            from_ref[k] = True
        V[:, k] *= sign
        skew[k] *= sign
    V[:, 2] = np.cross(V[:, 0], V[:, 1])
    proj3 = Q @ V[:, 2]
    sq3 = proj3 * proj3
    skew3 = np.mean(sq3 * proj3) / max(float(np.mean(sq3)), 1e-300) ** 1.5
    return PcaFrame(
        T_oct_sample=make_T(V, centroid),
        eigenvalues_mm2=eigenvalues,
        skewness=np.array([skew[0], skew[1], skew3]),
        sign_from_reference=(from_ref[0], from_ref[1]),
        n_points=len(P),
    )
