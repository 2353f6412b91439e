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
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T, pose_error

__all__ = [
    "MAX_REVOLUTION_GROWTH",
    "MIN_INFO_RATIO",
    "MIN_ROLL_RATIO",
    "SURE_ROLL_RATIO",
    "UNTOLD_SLIDE_MM",
    "FreeDof",
    "FreeReading",
    "Observability",
    "observability",
    "read_free",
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
#: (0.0003-0.0007), whose bumps tell it only to the fit's probe (``read_free``).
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


#: The offsets (deg for a roll, mm for a slide) at which ``read_free`` probes the fit.
_ROLL_STEPS_DEG = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 180.0)
_SLIDE_STEPS_MM = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
#: Measured on first estimates (``rig``, half preset): the round slab's median distance of
#: the cloud to the reference rose from 1.27 µm at its best to 1.41 at 2° and 1.66 at 4° (its
#: bumps tell the turn: read 0.06-0.21° off the truth); the lying core's and the standing
#: core's wandered by ±5 % over ±8° (their reads 0.9° and 34° off). A free DoF counts as told
#: by its fit (steered by its reading) only where the median rises beyond this factor within
#: ``RESOLVED_*`` of the best on both sides: a clear valley, which the ±5 % wander of a flat
#: profile never makes (the round slab: 1.31x at 4°; the cores: 1.08x at 8°). Elsewhere the
#: DoF is held at the reference's. Either way its width is how far the fit stays within this
#: factor (a flat one's: ≥ 8°; a told one's: ≤ ``RESOLVED_*``, at least the finest step).
VALLEY = 1.2
RESOLVED_DEG = 4.0
RESOLVED_MM = 0.02
#: An untold roll's width: any angle (``FreeReading.words``: "any angle" from 180° up).
UNTOLD_ROLL_DEG = 180.0
#: An untold slide's width: not measured. The probe's fit is point-to-plane: a flat top
#: whose walls the beam does not see fits as well slid anywhere its cloud stays on the top,
#: so its valley is that plateau, cut by the probe's coarse steps (0.5 mm, then 1 mm) and
#: read about a best that is noise on it. The tilted box put back 0.5 mm off (hard cases,
#: full preset) read ±377 µm along e1 with its truth 639 µm off: a FALSE bound. Nothing the
#: cloud tells bounds such a slide (the sample may be larger than the field of view), so no
#: figure is quoted (``FreeReading.words``: "not measured").
UNTOLD_SLIDE_MM = float("inf")


@dataclasses.dataclass(frozen=True)
class FreeReading:
    """An estimate's free DoF: how far it read each from the reference and how far off it
    could be and fit as well."""

    observability: Observability
    sizes: FloatArray
    """The estimate's free parts as the fit reads them (``split``'s units: deg, mm): ICP's
    result moved to the best probed offset."""
    widths: FloatArray
    """How far each could move and fit the reference nearly as well (``VALLEY``); an untold
    roll's ``UNTOLD_ROLL_DEG`` (any angle), an untold slide's ``UNTOLD_SLIDE_MM`` (infinite:
    not measured): the shape does not tell it."""
    resolved: tuple[bool, ...] = ()
    """Per DoF: its width within ``RESOLVED_*``: the estimate keeps the reading (else it is
    held at the reference's)."""

    def bounds(self) -> FloatArray:
        """How far the sample may lie from its reference along each (|read| + width)."""
        return np.abs(self.sizes) + self.widths

    def words(self) -> str:
        """'roll about the sample's long axis (e1) undetermined (± 2.1°): …' per DoF."""
        parts = []
        told = self.resolved or (False,) * len(self.widths)
        for dof, b, w, fit in zip(
            self.observability.free, self.bounds(), self.widths, told, strict=True
        ):
            if dof.rotation:
                size = "any angle" if b >= 180.0 else f"± {b:.2f}°"
            else:  # an untold slide's bound is not measured (``UNTOLD_SLIDE_MM``): no figure
                size = f"± {1000 * b:.0f} µm" if np.isfinite(b) else "not measured"
            if fit:  # steered by its reading, which only the fit's residual tells
                parts.append(
                    f"{dof.words()} weakly determined ({size}): the shape tells it to within "
                    f"{w:g}{'°' if dof.rotation else ' mm'} only, outside the tolerance test"
                )
            else:
                parts.append(f"{dof.words()} undetermined ({size}): the shape does not tell it")
        return "; ".join(parts)


def _T_of_error(T_reference: FloatArray, error: FloatArray) -> FloatArray:
    """The pose whose ``pose_error`` from ``T_reference`` is ``error``."""
    R = Rotation.from_rotvec(np.deg2rad(error[3:])).as_matrix()
    return make_T(R.T @ T_reference[:3, :3], T_reference[:3, 3] - error[:3])


def _mean_square_mm2(reference: ReferenceModel, X: FloatArray, *, cap_mm: float = 0.05) -> float:
    index = reference.coarse_index
    d, j = index.query(X, k=1, distance_upper_bound=0.15)
    ok = np.isfinite(d)
    r = np.full(len(X), cap_mm)
    N = np.asarray(reference.cloud_coarse.normals)
    r[ok] = np.abs(np.einsum("ij,ij->i", X[ok] - index.data[j[ok]], N[j[ok]]))
    return float(np.mean(np.minimum(r, cap_mm) ** 2)) if len(r) else cap_mm**2


def read_free(
    reference: ReferenceModel,
    obs: Observability,
    points_mm: npt.ArrayLike,
    *,
    T_oct_sample: npt.ArrayLike,
    first: FreeReading | None = None,
) -> tuple[FloatArray, FreeReading]:
    """An estimate's free DoF. On a run's first estimate (``first`` None) each is read off
    the fit itself: the cloud mapped onto the reference with the free part moved by
    ±``_*_STEPS``; told where the median distance rises beyond ``VALLEY`` within
    ``RESOLVED_*`` of its best, else untold (either way its width
    ``VALLEY``'s). Only the first is probed: near the goal the scan samples the surface where
    the reference did, and every DoF then fits best at the reference's (the standing core's
    turn showed a valley 1.4° wide there, 23° from its truth). Later estimates keep ICP's
    reading of a told DoF and are **held** at the reference's along an untold one, so the
    loop never steers by what the shape does not tell (the standing core steered by its read,
    34° off its truth, ended 39° off); the bound of an untold one is then the first read's
    size plus its width, since nothing moved it. ~25 ms on the first estimate."""
    T = np.asarray(T_oct_sample, dtype=np.float64)
    sizes = obs.sizes(T)
    if first is None:
        first = _probe(reference, obs, points_mm, T=T, sizes=sizes)
        sizes = first.sizes
    told = np.array(first.resolved, dtype=bool)
    shown = np.where(told, sizes, first.sizes)
    reading = FreeReading(
        observability=obs, sizes=shown, widths=first.widths, resolved=first.resolved
    )
    return obs.held(T, np.where(told, sizes, 0.0)), reading


def _probe(
    reference: ReferenceModel,
    obs: Observability,
    points_mm: npt.ArrayLike,
    *,
    T: FloatArray,
    sizes: FloatArray,
) -> FreeReading:
    """``read_free``'s probe of the fit along each free DoF (the first estimate's)."""
    T_ref = reference.T_oct_sample
    P = np.asarray(points_mm, dtype=np.float64)
    P = P[:: max(1, len(P) // 3000)]
    sizes = sizes.copy()
    widths = np.zeros(len(sizes))
    resolved = []
    for k, dof in enumerate(obs.free):
        steps = _ROLL_STEPS_DEG if dof.rotation else _SLIDE_STEPS_MM
        offsets = np.array([0.0, *steps, *(-s for s in steps)])
        fits = []
        for off in offsets:
            probe = sizes.copy()
            probe[k] += off
            T_probe = obs.held(T, probe)
            fits.append(reference.start_residual_mm(apply_T(T_ref @ invert_T(T_probe), P)))
        fit = np.array(fits)
        best = float(offsets[int(np.argmin(fit))])
        valley = float(np.max(np.abs(offsets[fit <= VALLEY * fit.min()] - best)))
        told = valley <= (RESOLVED_DEG if dof.rotation else RESOLVED_MM)
        # The bound's width is the valley's, never under the probe's finest step: ICP's
        # reading near the goal lies anywhere in it (the width within 5 % of the best,
        # 0-0.5°, was broken by 0.3-2.4° in the domain run: the round slab's turn, the lying
        # core's roll). An untold roll's is any angle: a valley wider than ``RESOLVED_DEG``
        # is the first view's difference from the reference's, not the shape telling it
        # (the turned domain run's standing core 40: a valley of ±16°, its truth 28° off);
        # an untold slide's is not measured (``UNTOLD_SLIDE_MM``: a plateau, not a valley).
        untold = UNTOLD_ROLL_DEG if dof.rotation else UNTOLD_SLIDE_MM
        widths[k] = max(valley, steps[0]) if told else untold
        if not told:
            sizes[k] += best  # the fit's best read; a told one keeps ICP's
        resolved.append(bool(told))
    return FreeReading(observability=obs, sizes=sizes, widths=widths, resolved=tuple(resolved))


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
    R = reference.T_oct_sample[:3, :3]
    free = []
    for k in np.flatnonzero(ratios < max(min_ratio, min_roll_ratio)):
        v = V[:, k]
        # A roll about an axis off the centroid couples a slide: |rotation part| is
        # 1/√(1 + (d/L)²) for an axis at d from it. The lying core's lies ~0.9 L beneath its
        # top's centroid (0.75); a roll counts where d ≤ 1.33 L (0.6): the nearly square
        # slab's weakest mode, a slide with a turn (0.50, ratio 0.0054), is not one.
        rotation = bool(np.linalg.norm(v[3:]) >= 0.6)
        if ratios[k] >= (min_roll_ratio if rotation else min_ratio):
            continue
        point = np.zeros(3)
        spread = (0.0, 0.0)
        part = v[3:] if rotation else v[:3]
        axis = R.T @ (part / np.linalg.norm(part))  # in the body frame
        if rotation:  # the velocity at the centroid is ω x (c - p): p = c + ω x v / |ω|²
            omega = v[3:] / length
            line = refined_axis(
                reference,
                axis=part / np.linalg.norm(part),
                point_mm=c + np.cross(omega, v[:3]) / float(omega @ omega),
            )
            if ratios[k] >= SURE_ROLL_RATIO and line.growth() > MAX_REVOLUTION_GROWTH:
                continue  # weak, but the shape tells it: ICP reads it as any other DoF
            axis, point = R.T @ line.axis, R.T @ (line.point_mm - c)
            spread = (line.tilt_rms_deg, line.offset_rms_mm)
        free.append(
            FreeDof(
                direction=v.copy(),
                ratio=float(ratios[k]),
                rotation=rotation,
                axis=axis,
                point_mm=point,
                sample_axis=int(np.argmax(np.abs(axis))),
                axis_rms_deg=spread[0],
                line_rms_mm=spread[1],
            )
        )
    return Observability(
        ratios=ratios,
        length_mm=length,
        free=_aligned_slides(tuple(free)),
        T_reference=reference.T_oct_sample,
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
