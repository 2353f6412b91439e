"""Rigid transforms, θu rotation vectors and 6-vector poses.

A transform ``T_a_b`` is a 4x4 homogeneous matrix mapping coordinates in frame b to frame a.
Lengths are mm; angles are radians inside these functions unless a name says ``_deg``.
Conversions go through ``scipy.spatial.transform.Rotation`` (rotation vector = θu).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]


def skew(v: npt.ArrayLike) -> FloatArray:
    """[v]x, the skew-symmetric matrix with [v]x w = v x w."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def make_T(R: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None) -> FloatArray:
    """Homogeneous transform from a rotation matrix and a translation (mm)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def invert_T(T: npt.ArrayLike) -> FloatArray:
    """Inverse of a rigid transform, in closed form."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def apply_T(T: npt.ArrayLike, points: npt.ArrayLike) -> FloatArray:
    """Maps (n, 3) points by T."""
    T = np.asarray(T, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def theta_u(R: npt.ArrayLike) -> FloatArray:
    """θu (rotation vector, rad) of a rotation matrix."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def rotation_from_theta_u(theta_u_rad: npt.ArrayLike) -> FloatArray:
    """Rotation matrix of a θu rotation vector (rad)."""
    return Rotation.from_rotvec(np.asarray(theta_u_rad, dtype=np.float64)).as_matrix()


def pose_to_T(pose: npt.ArrayLike) -> FloatArray:
    """6-vector ``[t_x, t_y, t_z (mm), θu_x, θu_y, θu_z (deg)]`` (table2.json's form) to 4x4."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (6,):
        raise ValueError(f"a pose is 6 numbers (mm, mm, mm, deg, deg, deg), got shape {p.shape}")
    return make_T(rotation_from_theta_u(np.deg2rad(p[3:])), p[:3])


def T_to_pose(T: npt.ArrayLike) -> FloatArray:
    """4x4 to the 6-vector ``[t (mm), θu (deg)]``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], np.rad2deg(theta_u(T[:3, :3]))])


def pose_error(T_oct_ref: npt.ArrayLike, T_oct_cur: npt.ArrayLike) -> FloatArray:
    """The error with the paper's printed sign, reference − current: ``(t* - t, θu(R* Rᵀ))``
    as a 6-vector in mm and deg, both expressed in the ``oct`` frame."""
    A = np.asarray(T_oct_ref, dtype=np.float64)
    B = np.asarray(T_oct_cur, dtype=np.float64)
    dt = A[:3, 3] - B[:3, 3]
    dr = np.rad2deg(theta_u(A[:3, :3] @ B[:3, :3].T))
    return np.concatenate([dt, dr])


def pose_errors(T_oct_ref: npt.ArrayLike, T_oct_curs: npt.ArrayLike) -> FloatArray:
    """(m, 6) ``pose_error`` of each of the (m, 4, 4) ``T_oct_curs``, the same numbers: each
    rotation's product as there, their θu in one call (scipy's Rotation costs ~0.1 ms a
    call however many rotations it holds)."""
    A = np.asarray(T_oct_ref, dtype=np.float64)
    Bs = np.asarray(T_oct_curs, dtype=np.float64)
    dt = A[:3, 3] - Bs[:, :3, 3]
    rel = np.array([A[:3, :3] @ B[:3, :3].T for B in Bs])
    dr = np.rad2deg(Rotation.from_matrix(rel).as_rotvec())
    return np.concatenate([dt, dr], axis=1)


def is_rotation(R: npt.ArrayLike, *, atol: float = 1e-6) -> bool:
    """True for a proper rotation matrix (orthonormal, det = +1)."""
    R = np.asarray(R, dtype=np.float64)
    return (
        R.shape == (3, 3)
        and bool(np.allclose(R.T @ R, np.eye(3), atol=atol))
        and bool(np.isclose(np.linalg.det(R), 1.0, atol=atol))
    )
