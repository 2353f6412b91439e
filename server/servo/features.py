"""The 3D visual feature ``s = (t, θu)`` and its interaction matrices (paper, section II-C).

ViSP's vpFeature role: the feature owns its error and its interaction matrix; ``law.py``
composes them into a control law. Inside: mm, rad, s.

Conventions (SPEC §3), settled numerically in ``tests/servo/test_law.py``:

- ``t`` is the sample's centroid in the ``oct`` frame, ``θu`` the rotation vector of
  ``R R*ᵀ`` (``R = R_oct_sample`` now, ``R*`` at the reference): the rotation, in the
  ``oct`` frame, that takes the reference orientation to the current one. ``e = s - s*`` with
  ``s* = (t*, 0)``; ``geometry.pose_error`` prints ``-e`` (in deg) with the paper's sign.
- **Sample-twist form.** ``(v_o, ω_o)`` = the sample's twist in the ``oct`` frame, ``v_o`` the
  velocity of its centroid, ``Ṙ = [ω_o]x R``. Then ``ė = diag(I, L_θu) (v_o, ω_o)`` with
  ``L_θu`` exactly eq. 11 (it is the inverse left Jacobian of SO(3)).
- **Camera form.** ``v_c = (v, ω)`` = the equivalent scanner twist in the (current) ``oct``
  frame, as if the scanner moved around a fixed sample: ``ω_o = -ω``, ``v_o = -v - ω x t``.
  Seen from that virtual eye-in-hand camera the paper's rotation feature is
  ``θu(c*Rc) = θu(R* Rᵀ) = -θu``, so the camera-form error is ``e_c = (t - t*, -θu)``, and
  ``ė_c = L_3D v_c`` holds *exactly* with eq. 10 as printed and eq. 11 evaluated at our ``θu``
  (equivalently ViSP's ``cdRc`` form ``I + (θ/2)[u]x + …`` at ``θu(c*Rc)``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray, skew, theta_u

#: Below this angle (rad) the θ-dependent coefficients use their Taylor series: the closed
#: forms are 0/0 at θ = 0 and lose digits to cancellation close to it.
SERIES_BELOW_RAD = 1e-2


def feature_error(T_oct_sample: npt.ArrayLike, T_oct_sample_ref: npt.ArrayLike) -> FloatArray:
    """``e = s - s* = (t - t*, θu(R R*ᵀ))`` as a (6,) vector in mm and rad."""
    T = np.asarray(T_oct_sample, dtype=np.float64)
    T_ref = np.asarray(T_oct_sample_ref, dtype=np.float64)
    return np.concatenate([T[:3, 3] - T_ref[:3, 3], theta_u(T[:3, :3] @ T_ref[:3, :3].T)])


def camera_feature_error(e: npt.ArrayLike) -> FloatArray:
    """The paper's camera-form error ``e_c = (t - t*, θu(c*Rc)) = (t - t*, -θu)`` of ``e``."""
    e = as_feature_error(e)
    return np.concatenate([e[:3], -e[3:]])


def _theta(theta_u_rad: npt.ArrayLike) -> tuple[FloatArray, float]:
    phi = np.asarray(theta_u_rad, dtype=np.float64)
    if phi.shape != (3,):
        raise ValueError(f"θu is a 3-vector (rad), got shape {phi.shape}")
    return phi, float(np.linalg.norm(phi))


def as_feature_error(e: npt.ArrayLike) -> FloatArray:
    """``e`` as a float (6,) array (mm x3, rad x3), or ValueError."""
    a = np.asarray(e, dtype=np.float64)
    if a.shape != (6,):
        raise ValueError(f"expected a 6-vector (mm x3, then rad x3), got shape {a.shape}")
    return a


def L_theta_u(theta_u_rad: npt.ArrayLike) -> FloatArray:
    """``L_θu = I - (θ/2)[u]x + (1 - sinc θ / sinc²(θ/2)) [u]x²``, so that
    ``d(θu)/dt = L_θu ω_o`` for ``Ṙ = [ω_o]x R``."""  # eq. 11
    phi, th = _theta(theta_u_rad)
    # Written on [θu]x = θ[u]x so that θ = 0 needs no axis: the [u]x² coefficient / θ².
    if th < SERIES_BELOW_RAD:
        c2 = 1.0 / 12.0 + th**2 / 720.0 + th**4 / 30240.0
    else:
        c2 = (1.0 - np.sinc(th / np.pi) / np.sinc(th / (2.0 * np.pi)) ** 2) / th**2
    S = skew(phi)
    return np.eye(3) - 0.5 * S + c2 * (S @ S)


def L_theta_u_inv(theta_u_rad: npt.ArrayLike) -> FloatArray:
    """Closed-form inverse of eq. 11 (the left Jacobian of SO(3)):
    ``I + ((1 - cos θ)/θ) [u]x + (1 - sinc θ) [u]x²``. It maps θu to itself."""
    phi, th = _theta(theta_u_rad)
    if th < SERIES_BELOW_RAD:
        c1 = 0.5 - th**2 / 24.0 + th**4 / 720.0
        c2 = 1.0 / 6.0 - th**2 / 120.0 + th**4 / 5040.0
    else:
        c1 = (1.0 - np.cos(th)) / th**2
        c2 = (th - np.sin(th)) / th**3
    S = skew(phi)
    return np.eye(3) + c1 * S + c2 * (S @ S)


def interaction_matrix(theta_u_rad: npt.ArrayLike) -> FloatArray:
    """Sample-twist form: the (6, 6) ``diag(I, L_θu)`` with ``ė = L (v_o, ω_o)``."""
    L = np.eye(6)
    L[3:, 3:] = L_theta_u(theta_u_rad)
    return L


def L_3d(t_mm: npt.ArrayLike, theta_u_rad: npt.ArrayLike) -> FloatArray:
    """Camera form: ``L_3D = [[-I, [t]x], [0, L_θu]]`` with ``ė_c = L_3D v_c`` (module
    docstring: ``e_c = camera_feature_error(e)``, ``θu`` = our feature)."""  # eq. 10
    L = np.zeros((6, 6))
    L[:3, :3] = -np.eye(3)
    L[:3, 3:] = skew(t_mm)
    L[3:, 3:] = L_theta_u(theta_u_rad)
    return L


def L_3d_inv(t_mm: npt.ArrayLike, theta_u_rad: npt.ArrayLike) -> FloatArray:
    """Closed-form inverse of eq. 10: ``[[-I, [t]x L_θu⁻¹], [0, L_θu⁻¹]]``."""
    Li = L_theta_u_inv(theta_u_rad)
    M = np.zeros((6, 6))
    M[:3, :3] = -np.eye(3)
    M[:3, 3:] = skew(t_mm) @ Li
    M[3:, 3:] = Li
    return M
