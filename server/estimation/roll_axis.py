"""A free roll's axis line refined on the reference itself (issue 24's domain run).

The information matrix's weakest eigenvector (``observability``) gives a roll's axis only as
well as the reference's normals tell it: the standing cores' came out 0.30-0.40° off their
true axis (and its line 11-24 µm off), the lying core's 1.4°. A sample turned by ψ about its
true axis and held at the reference's about that estimate is then tilted by ~2 sin(ψ/2) δ:
the domain run's standing cores turned 26-28° converged 0.155° and 0.185° off (FALSE), and
those turned up to 25° carried 0.1-0.2° of it.

The shape itself is what tells the axis: a surface of revolution turned about its own axis
lies on itself. So the reference's coarse cloud is turned by ± one of ``TURNS_DEG`` about
a candidate line and laid on itself (point to plane, robust), and the line (its direction's
two tilts, its point's two offsets) is moved to where it lies best, from the eigenvector's.
~0.1-0.3 s, once per reference. How well it lies there (``RollAxis.growth``, against a 5°
turn's) tells whether the shape is a surface of revolution at all (``observability``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from server.estimation.icp import ReferenceModel
from server.geometry.transforms import FloatArray

__all__ = ["FLOOR_TURN_DEG", "MIN_OVERLAP", "TURNS_DEG", "RollAxis", "refined_axis"]

#: The turns (±, deg) the cloud may be laid on itself by, the largest first: the largest at
#: which ``MIN_OVERLAP`` of the turned cloud still finds the reference near is taken. An axis
#: δ off moves the cloud by ~2 sin(turn/2) δ r; a roll about the beam (a standing core's)
#: keeps its seen top seen at any turn (60°: its axis within 0.07-0.15° of the truth, 0.13-0.17°
#: at 30°), one about a horizontal axis turns a half-seen side away (the lying core's: 0.18-0.24°
#: at 30°, 0.38-0.44° at 60°).
TURNS_DEG = (60.0, 45.0, 30.0, 15.0)
MIN_OVERLAP = 0.8
#: The small turn (deg) whose self-fit is the reference's resampling floor (``RollAxis``): a
#: point 0.5 mm off the axis moves 44 µm, beyond the half grid's pitch, so it lands anywhere
#: between samples, while a shape not of revolution has hardly moved off itself.
FLOOR_TURN_DEG = 5.0
#: Residuals are robust beyond this (mm): a point turned off the seen part of the surface.
_SCALE_MM = 0.01
#: Residuals capped here (mm), as where no reference point lies within ``_NEAR_MM``.
_CAP_MM = 0.05
_NEAR_MM = 0.15
#: Points used at most (every k-th of the coarse cloud).
_MAX_POINTS = 2500
#: How far the fit may move the line from the eigenvector's (rad of tilt, mm of offset).
_MAX_TILT_RAD = np.deg2rad(5.0)
_MAX_SHIFT_MM = 0.2
#: The fit's own covariance times this² is the line's. Left at 1: against the mesh's axis
#: (the domain run's 16 core references, seed 1, half grid) the refined axis lay 0.2-3.1x
#: its rms off (one lying core 11x), which ``trace_bound.AXIS_COVERAGE`` takes up; its line 2-56x
#: (the core's 15 µm bow puts the mesh's centre line ~10 µm off the line the shape turns
#: about: that reading is no truth to calibrate by).
AXIS_INFLATION = 1.0


@dataclasses.dataclass(frozen=True)
class RollAxis:
    """A roll's axis line found by laying the reference on itself turned about it."""

    axis: FloatArray
    """(3,) unit: the axis, oct frame."""
    point_mm: FloatArray
    """(3,) a point of its line, oct frame."""
    turn_deg: float
    """The turn (±) the cloud was laid on itself by (one of ``TURNS_DEG``)."""
    self_fit_mm: float
    """The median |point-to-plane distance| of the cloud turned by ± ``turn_deg`` about the
    line to the reference (its points that find the reference within ``_NEAR_MM``)."""
    floor_mm: float
    """The same turned by ± ``FLOOR_TURN_DEG`` only: the points land between the reference's
    samples, so this is its noise at its pitch, the floor a surface of revolution's
    ``self_fit_mm`` stays near at any turn."""
    tilt_rms_deg: float = 0.0
    """The rms of how far the line's direction may lie off the fit's (its two tilts'
    covariance from the fit's Jacobian and residuals, ``_spread``)."""
    offset_rms_mm: float = 0.0
    """The same for the line's offset across it."""

    def growth(self) -> float:
        """``self_fit_mm`` over ``floor_mm``: how much more a large turn moves the surface
        off itself than the resampling does."""
        return self.self_fit_mm / max(self.floor_mm, 1e-9)


def refined_axis(reference: ReferenceModel, *, axis: FloatArray, point_mm: FloatArray) -> RollAxis:
    """The line (oct frame) of the roll about which the reference's coarse cloud lies best on
    itself turned by ± one of ``TURNS_DEG``, from ``axis`` and ``point_mm`` (the
    eigenvector's line, oct frame), and how well it lies there."""
    pc = reference.cloud_coarse
    P = np.asarray(pc.points)[:: max(1, len(pc.points) // _MAX_POINTS)]
    index, N = reference.coarse_index, np.asarray(pc.normals)
    a0 = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    u = np.cross(a0, [1.0, 0.0, 0.0] if abs(a0[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(a0, u)
    p0 = np.asarray(point_mm, dtype=np.float64)

    def line(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        a = a0 + x[0] * u + x[1] * w
        return a / np.linalg.norm(a), p0 + x[2] * u + x[3] * w

    def turned(turn_deg: float, a: FloatArray, p: FloatArray) -> FloatArray:
        R = Rotation.from_rotvec(np.deg2rad(turn_deg) * a).as_matrix()
        return (P - p) @ R.T + p

    def overlap(turn_deg: float) -> float:
        d, _ = index.query(turned(turn_deg, a0, p0), k=1, distance_upper_bound=_NEAR_MM)
        return float(np.mean(np.isfinite(d)))

    turn = next((t for t in TURNS_DEG if overlap(t) >= MIN_OVERLAP), TURNS_DEG[-1])

    def residuals(x: FloatArray, *, turn: float = turn) -> FloatArray:
        a, p = line(x)
        out = []
        for sign in (1.0, -1.0):
            X = turned(sign * turn, a, p)
            d, j = index.query(X, k=1, distance_upper_bound=_NEAR_MM)
            ok = np.isfinite(d)
            r = np.full(len(X), _CAP_MM)
            r[ok] = np.einsum("ij,ij->i", X[ok] - index.data[j[ok]], N[j[ok]])
            out.append(np.clip(r, -_CAP_MM, _CAP_MM))
        return np.concatenate(out)

    bound = np.array([_MAX_TILT_RAD, _MAX_TILT_RAD, _MAX_SHIFT_MM, _MAX_SHIFT_MM])
    fit = least_squares(
        residuals,
        np.zeros(4),
        bounds=(-bound, bound),
        loss="soft_l1",
        f_scale=_SCALE_MM,
        diff_step=np.array([1e-3, 1e-3, 2e-3, 2e-3]),
        max_nfev=200,
    )
    a, p = line(fit.x)
    tilt_rms_rad, offset_rms_mm = _spread(fit.jac, fit.fun)
    return RollAxis(
        axis=a,
        point_mm=p,
        turn_deg=turn,
        self_fit_mm=_median_matched(fit.fun),
        floor_mm=_median_matched(residuals(fit.x, turn=FLOOR_TURN_DEG)),
        tilt_rms_deg=float(np.rad2deg(tilt_rms_rad)),
        offset_rms_mm=offset_rms_mm,
    )


def _spread(jac: FloatArray, fun: FloatArray) -> tuple[float, float]:
    """The rms (rad, mm) of the line's two tilts and two offsets: the Gauss-Newton covariance
    (JᵀJ)⁻¹ s² of the robust fit, s² over the matched residuals (the capped ones, turned off
    the seen surface, tell nothing), inflated by ``AXIS_INFLATION``."""
    J = np.asarray(jac, dtype=np.float64)
    r = np.asarray(fun, dtype=np.float64)
    matched = np.abs(r) < _CAP_MM
    if np.count_nonzero(matched) <= 4:
        return float(_MAX_TILT_RAD), float(_MAX_SHIFT_MM)
    s2 = float(np.mean(r[matched] ** 2)) * len(r) / max(len(r) - 4, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return float(_MAX_TILT_RAD), float(_MAX_SHIFT_MM)
    tilt = AXIS_INFLATION * float(np.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))
    offset = AXIS_INFLATION * float(np.sqrt(max(cov[2, 2] + cov[3, 3], 0.0)))
    return min(tilt, float(_MAX_TILT_RAD)), min(offset, float(_MAX_SHIFT_MM))


def _median_matched(r: FloatArray) -> float:
    """The median |residual| of the points that found the reference (not capped)."""
    matched = np.abs(r[np.abs(r) < _CAP_MM])
    return float(np.median(matched)) if len(matched) else _CAP_MM
