"""Which pose DoF a reference's own shape leaves undetermined (issue 24, point 1).

Point-to-plane ICP measures a small motion ``(δt, δω)`` of the reference through the residuals
``r_i = n_i · (δt + δω × (p_i − c))`` of its points ``p_i`` with normals ``n_i`` (``c``: the
sample frame's origin, the centroid, about which the loop's errors turn). Their information
matrix ``H = Σ J_iᵀ J_i`` with ``J_i = [n_iᵀ, ((p_i − c) × n_i)ᵀ / L]`` (rotations scaled by the
cloud's RMS radius ``L``, so that both halves are mm at the sample's size) says how well each
combination is told: a motion along an eigenvector of eigenvalue λ moves the residuals by
``√λ`` per unit. A surface of revolution (a core's side, a round slab's outline without its
bumps) leaves the rotation about its axis with λ ≈ 0: the scan looks the same rolled.

A DoF counts as **undetermined** where ``λ / λ_max`` is under ``MIN_ROLL_RATIO`` (0.006) for a
roll (from ``SURE_ROLL_RATIO`` up only where the shape lies on itself turned about the roll's
axis: a surface of revolution), ``MIN_INFO_RATIO`` (0.003) for a slide: an estimate's scatter
along an eigenvector grows as ``1/√λ``, and the ant's roll, the weakest DoF the paper's trials
converge on (ratio 0.010 at the half preset, ``rig``; its roll scatters by 0.06° rms at the
full preset, ``IcpParams.fine_tukey_mm``), sets the scale. Measured on the half preset's references
(``rig``): fly 0.024, degraded fly 0.024, branch 0.016, ant 0.010 (a roll), the slabs
0.005-0.008 (their in-plane slide, told by the rim: first estimates within 1-4 µm), against
the lying core's roll 0.0010-0.0040 (0.5° off and "noisier than the tolerance" at 0.0040),
the standing core's and the round slab's turn about their axis 0.0003-0.0010.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.estimation.icp import ReferenceModel
from server.estimation.roll_axis import refined_axis
from server.geometry.transforms import FloatArray, invert_T, make_T, pose_error

__all__ = [
    "MAX_REVOLUTION_GROWTH",
    "MIN_INFO_RATIO",
    "MIN_ROLL_RATIO",
    "SURE_ROLL_RATIO",
    "FreeDof",
    "Observability",
    "observability",
]

#: Eigenvalue ratio (to the largest) under which a slide is undetermined (module docstring) ...
MIN_INFO_RATIO = 0.003
#: ... and under which a roll is: the lying core's roll read 0.0010-0.0040 over its trials'
#: references (at 0.0040 it failed as "noisier than the tolerance", 0.5° off), the ant's 0.010.
MIN_ROLL_RATIO = 0.006
#: A roll between this and ``MIN_ROLL_RATIO`` is free only where the shape is a surface of
#: revolution about it (``MAX_REVOLUTION_GROWTH``): the domain run's ant 115 (half grid) read
#: 0.0040 and was held, its truth 4° off, a FALSE converged. Under it (a scatter ≳ 2.2x the
#: ant's 0.06° rms at 0.010) the roll is free whatever the shape: the round slab's turn
#: (0.0003-0.0007), whose bumps tell it only to the fit's probe (``free_reading.read_free``).
SURE_ROLL_RATIO = 0.002
#: The reference turned about the roll's axis and laid on itself (``RollAxis.growth``: its
#: median residual over the 5° turn's, its own noise at its pitch), over the domain run's
#: references (seed 1; half grid, 25 of each, and the turned run's; full grid, 8 of each):
#: the standing cores 1.10-1.61, the lying cores 1.41-1.83, the round slabs 3.4-5.1 (their
#: bumps; free by their ratio), the ants 2.25-2.8 (half; 115: 2.68, 3.1 on the full grid).
MAX_REVOLUTION_GROWTH = 2.0
_AXIS_WORDS = ("long axis (e1)", "middle axis (e2)", "axis along the beam (e3)")


@dataclasses.dataclass(frozen=True)
class FreeDof:
    """A combination of the pose's DoF that the reference's shape does not tell."""

    direction: FloatArray
    """(6,) unit eigenvector in the scaled space ``(δt mm, δω rad x length_mm)``, oct frame."""
    ratio: float
    """Its information eigenvalue over the largest."""
    rotation: bool
    """Mostly a rotation (a roll about an axis line); else a slide."""
    axis: FloatArray
    """(3,) unit: the roll's axis, or the slide's direction, in the reference's body frame."""
    point_mm: FloatArray
    """(3,) a point of the roll's axis line in the reference's body frame (its sample frame;
    the origin for a slide)."""
    sample_axis: int
    """The sample frame's axis it lies closest to (0: e1, 1: e2, 2: e3)."""
    axis_rms_deg: float = 0.0
    """A roll's: how far its axis may lie off the true one, rms (``RollAxis.tilt_rms_deg``):
    holding the roll about an axis δ off the truth's tilts the rest by ~2 sin(ψ/2) δ."""
    line_rms_mm: float = 0.0
    """A roll's: how far its axis line may lie off the true one across it, rms (mm)."""

    def words(self) -> str:
        """'roll about the sample's long axis (e1)', 'translation along …'."""
        what = "roll about" if self.rotation else "translation along"
        return f"{what} the sample's {_AXIS_WORDS[self.sample_axis]}"

    def motion(self, size: float) -> FloatArray:
        """4x4 in the body frame: the roll by ``size`` degrees about the axis line (or the
        slide by ``size`` mm along it)."""
        if not self.rotation:
            return make_T(np.eye(3), size * self.axis)
        R = Rotation.from_rotvec(np.deg2rad(size) * self.axis).as_matrix()
        return make_T(R, self.point_mm - R @ self.point_mm)

    def size_of(self, D: FloatArray) -> float:
        """How far the body-frame motion ``D`` (the current pose in the reference's body frame)
        rolls about the axis (its twist, deg: swing-twist, exact at any angle) or slides."""
        if not self.rotation:
            return float(self.axis @ D[:3, 3])
        x, y, z, w = Rotation.from_matrix(D[:3, :3]).as_quat()
        twist = 2.0 * np.arctan2(float(np.array([x, y, z]) @ self.axis), w)
        return float(np.rad2deg((twist + np.pi) % (2.0 * np.pi) - np.pi))


@dataclasses.dataclass(frozen=True)
class Observability:
    """How well a reference tells each pose DoF."""

    ratios: FloatArray
    """(6,) the information eigenvalues over the largest, increasing."""
    length_mm: float
    """The cloud's RMS radius about its centroid: the rotations' scale."""
    free: tuple[FreeDof, ...]
    """The DoF under ``MIN_INFO_RATIO``, weakest first (none for a well-shaped sample)."""
    T_reference: FloatArray = dataclasses.field(default_factory=lambda: np.eye(4))
    """The reference's pose (s*): the errors are ``pose_error(T_reference, ·)``."""

    def _order(self) -> list[int]:
        """The free DoF's indices, rolls first: a roll about an axis line off the centroid
        moves it too, and free slides after it take that part along with the rest (the
        tilted box's turn about the beam, slides first, left 80-140 µm in the plane, which
        the shape does not tell, in the "determined" error)."""
        return sorted(range(len(self.free)), key=lambda k: not self.free[k].rotation)

    def held(self, T_oct_sample: npt.ArrayLike, sizes: npt.ArrayLike | None = None) -> FloatArray:
        """The pose with its free parts set to ``sizes`` (default 0: the reference's)."""
        T = np.asarray(T_oct_sample, dtype=np.float64)
        D = invert_T(self.T_reference) @ T
        for k in self._order():
            dof = self.free[k]
            target = 0.0 if sizes is None else float(np.asarray(sizes)[k])
            D = D @ invert_T(dof.motion(dof.size_of(D))) @ dof.motion(target)
        return self.T_reference @ D

    def sizes(self, T_oct_sample: npt.ArrayLike) -> FloatArray:
        """The pose's free parts (deg for a roll, mm for a slide) from the reference."""
        D = invert_T(self.T_reference) @ np.asarray(T_oct_sample, dtype=np.float64)
        out = np.zeros(len(self.free))
        for k in self._order():
            out[k] = self.free[k].size_of(D)
            D = D @ invert_T(self.free[k].motion(out[k]))
        return out

    def split(self, error: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """A pose error (t mm x3, θu deg x3; ``pose_error(T_reference, ·)``'s) without its
        free parts, and their sizes per ``free`` DoF (deg for a roll, mm for a slide)."""
        e = np.asarray(error, dtype=np.float64)
        if not self.free:
            return e.copy(), np.zeros(0)
        T = _T_of_error(self.T_reference, e)
        return pose_error(self.T_reference, self.held(T)), self.sizes(T)


def _T_of_error(T_reference: FloatArray, error: FloatArray) -> FloatArray:
    """The pose whose ``pose_error`` from ``T_reference`` is ``error``."""
    R = Rotation.from_rotvec(np.deg2rad(error[3:])).as_matrix()
    return make_T(R.T @ T_reference[:3, :3], T_reference[:3, 3] - error[:3])


def observability(
    reference: ReferenceModel,
    *,
    min_ratio: float = MIN_INFO_RATIO,
    min_roll_ratio: float = MIN_ROLL_RATIO,
) -> Observability:
    """The reference's information matrix over its downsampled cloud with its normals (the
    coarse scales' target, all of what constrains the pose: steep rims included) and the DoF
    it leaves undetermined. A few ms."""
    pc = reference.cloud_coarse
    P, N = np.asarray(pc.points), np.asarray(pc.normals)
    c = reference.T_oct_sample[:3, 3]
    Q = P - c
    length = float(np.sqrt(np.mean(np.einsum("ij,ij->i", Q, Q)))) if len(Q) else 1.0
    J = np.hstack([N, np.cross(Q, N) / max(length, 1e-6)])
    w, V = np.linalg.eigh(J.T @ J / max(len(P), 1))
    ratios = w / max(float(w[-1]), 1e-300)
    free = []
    for k in np.flatnonzero(ratios < max(min_ratio, min_roll_ratio)):
        dof = _free_dof(
            reference,
            V[:, k],
            ratio=float(ratios[k]),
            length_mm=length,
            min_ratio=min_ratio,
            min_roll_ratio=min_roll_ratio,
        )
        if dof is not None:
            free.append(dof)
    return Observability(
        ratios=ratios,
        length_mm=length,
        free=_aligned_slides(tuple(free)),
        T_reference=reference.T_oct_sample,
    )


def _free_dof(
    reference: ReferenceModel,
    v: FloatArray,
    *,
    ratio: float,
    length_mm: float,
    min_ratio: float,
    min_roll_ratio: float,
) -> FreeDof | None:
    """The information matrix's eigenvector ``v`` (of eigenvalue ratio ``ratio``) as a free
    DoF: a roll with its axis line refined on the reference, or a slide; None where it is
    told after all (over its kind's ratio, or a weak roll the shape tells)."""
    c = reference.T_oct_sample[:3, 3]
    R = reference.T_oct_sample[:3, :3]
    # A roll about an axis off the centroid couples a slide: |rotation part| is
    # 1/√(1 + (d/L)²) for an axis at d from it. The lying core's lies ~0.9 L beneath its
    # top's centroid (0.75); a roll counts where d ≤ 1.33 L (0.6): the nearly square
    # slab's weakest mode, a slide with a turn (0.50, ratio 0.0054), is not one.
    rotation = bool(np.linalg.norm(v[3:]) >= 0.6)
    if ratio >= (min_roll_ratio if rotation else min_ratio):
        return None
    point = np.zeros(3)
    spread = (0.0, 0.0)
    part = v[3:] if rotation else v[:3]
    axis = R.T @ (part / np.linalg.norm(part))  # in the body frame
    if rotation:  # the velocity at the centroid is ω x (c - p): p = c + ω x v / |ω|²
        omega = v[3:] / length_mm
        line = refined_axis(
            reference,
            axis=part / np.linalg.norm(part),
            point_mm=c + np.cross(omega, v[:3]) / float(omega @ omega),
        )
        if ratio >= SURE_ROLL_RATIO and line.growth() > MAX_REVOLUTION_GROWTH:
            return None  # weak, but the shape tells it: ICP reads it as any other DoF
        axis, point = R.T @ line.axis, R.T @ (line.point_mm - c)
        spread = (line.tilt_rms_deg, line.offset_rms_mm)
    return FreeDof(
        direction=v.copy(),
        ratio=ratio,
        rotation=rotation,
        axis=axis,
        point_mm=point,
        sample_axis=int(np.argmax(np.abs(axis))),
        axis_rms_deg=spread[0],
        line_rms_mm=spread[1],
    )


def _aligned_slides(free: tuple[FreeDof, ...]) -> tuple[FreeDof, ...]:
    """Two or more free slides span a plane (or space) in which their eigenvectors' slide
    parts lie anywhere, not orthogonal, and may all lie nearest one axis: the tilted box at
    the full preset named "e1" twice, and ``sizes`` split its slide by a skewed pair. Within
    their span, each is put along the sample axis it holds most of (the rest orthogonal):
    an orthonormal pair, one name each. One slide keeps its own axis."""
    slides = [k for k, dof in enumerate(free) if not dof.rotation]
    if len(slides) < 2:
        return free
    A = np.stack([free[k].axis for k in slides])
    basis = np.linalg.svd(A, full_matrices=False)[2]  # rows: an orthonormal span
    axes = []
    for _ in slides:  # the sample axis most inside what is left of the span, then deflate
        proj = basis.T @ basis
        j = int(np.argmax(np.linalg.norm(proj, axis=0)))
        a = proj[:, j] / np.linalg.norm(proj[:, j])
        axes.append(a)
        basis = basis - np.outer(basis @ a, a)
        basis = np.linalg.svd(basis, full_matrices=False)[2][: len(basis) - 1]
    # Each slide takes the new axis nearest its own (at most three: all pairings).
    near = np.abs(np.stack([free[k].axis for k in slides]) @ np.stack(axes).T)
    best = max(
        itertools.permutations(range(len(slides))),
        key=lambda order: sum(near[n, i] for n, i in enumerate(order)),
    )
    out = list(free)
    for k, i in zip(slides, best, strict=True):
        axis = axes[i] * (1.0 if float(free[k].axis @ axes[i]) >= 0.0 else -1.0)
        out[k] = dataclasses.replace(free[k], axis=axis, sample_axis=int(np.argmax(np.abs(axis))))
    return tuple(out)
