"""Random put-backs for ``octservo demo --random-putbacks N`` (issue 24's domain run): the
procedural shapes (the paper's insects and branch, the tissue slabs and cores), each trial's
reference anywhere in the central field, the sample put back uniformly within the robot's
reach (up to 3 mm off, 10° of tilt, 25° about z) or, with ``turned``, turned 25–35° about z,
as a person rarely puts a sample back square. The draws and the trial they make are shared
with the artefact soak (``put_back_trial``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.bench.trials import Six, Trial
from server.devices.sim.samples import PAPER_SAMPLE_NAMES, procedural_sample, visible_margin_mm
from server.devices.sim.tissue_shapes import TISSUE_SHAPES
from server.geometry.transforms import pose_to_T

__all__ = ["DOMAIN_SHAPES", "Reach", "put_back_trial", "random_putback_trials"]

#: The shapes a domain run draws from (the degraded fly is a change, not a shape).
DOMAIN_SHAPES: tuple[str, ...] = (
    *(n for n in PAPER_SAMPLE_NAMES if n != "degraded-fly"),
    *TISSUE_SHAPES,
)
#: The central field (mm, the scanner's frame): where a reference's centroid is drawn.
_CENTRAL_LO_MM = (3.0, 3.5, 0.5)
_CENTRAL_HI_MM = (5.0, 5.5, 1.2)
#: A draw is kept only where the whole visible surface lies this far inside the field.
_IN_VIEW_MARGIN_MM = 0.1
#: The paper's gains (TABLE II's tests 1-5, 7-9); the fast strategy steps dead-beat anyway.
_LAMBDA_T, _LAMBDA_R = 3.0, 0.52
_ZERO: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Reach:
    """How far from its reference a put-back is drawn (each uniform within its bound)."""

    shift_mm: float = 3.0
    """The centroid's shift at most (its norm; drawn uniform over the disc across and the
    depth range below, the norm kept within this)."""
    depth_mm: float = 0.3
    """The depth part at most (the sample rests on its mount: a hand changes it little)."""
    tilt_deg: float = 10.0
    """The tilt at most (the angle between the sample's axis into the mount before and
    after, about a random horizontal axis)."""
    turn_deg: tuple[float, float] = (0.0, 25.0)
    """The turn about the scanner's z, its magnitude within (lo, hi), either sense."""


#: ``--turned``: beyond the ±30° envelope or the travel for most, so a person re-places it.
TURNED = Reach(turn_deg=(25.0, 35.0))


def put_back_trial(
    base: Trial,
    *,
    test: int,
    reference: npt.ArrayLike,
    turn: Rotation,
    shift_mm: npt.ArrayLike,
    **update: Any,
) -> Trial:
    """``base`` with its reference at ``reference`` and the sample put back turned by
    ``turn`` about its centroid (in the scanner's frame) and shifted by ``shift_mm``."""
    ref = np.asarray(reference, dtype=np.float64)
    R = turn * Rotation.from_rotvec(np.deg2rad(ref[3:]))
    t = ref[:3] + np.asarray(shift_mm, dtype=np.float64)
    initial = [round(float(v), 4) for v in (*t, *np.rad2deg(R.as_rotvec()))]
    return base.model_copy(
        update={
            "test": test,
            "reference_pose": tuple(round(float(v), 4) for v in ref),
            "initial_pose": tuple(initial),
            "initial_error": None,
            "final_error": None,
            **update,
        }
    )


def _tilt_and_turn(rng: np.random.Generator, *, tilt_deg: float, turn_deg: float) -> Rotation:
    """A tilt of ``tilt_deg`` about a random horizontal axis after a turn about z."""
    axis = rng.normal(size=2)
    axis /= np.linalg.norm(axis)
    tilt = Rotation.from_rotvec(np.deg2rad(np.r_[axis * tilt_deg, 0.0]))
    return tilt * Rotation.from_rotvec(np.deg2rad([0.0, 0.0, turn_deg]))


def _reference(rng: np.random.Generator) -> Six:
    """Anywhere in the central field, any way round, tilted up to 8° (as the paper's)."""
    t = rng.uniform(_CENTRAL_LO_MM, _CENTRAL_HI_MM)
    R = _tilt_and_turn(rng, tilt_deg=rng.uniform(0.0, 8.0), turn_deg=rng.uniform(-180, 180))
    x, y, z, a, b, c = (float(v) for v in (*t, *np.rad2deg(R.as_rotvec())))
    return x, y, z, a, b, c


def _put_back(rng: np.random.Generator, reach: Reach) -> tuple[Rotation, np.ndarray, str]:
    """A turn and a shift uniform within ``reach``, and the draw in words."""
    lo, hi = reach.turn_deg
    turn_deg = rng.uniform(lo, hi) * rng.choice([-1.0, 1.0])
    tilt_deg = rng.uniform(0.0, reach.tilt_deg)
    R = _tilt_and_turn(rng, tilt_deg=tilt_deg, turn_deg=turn_deg)
    while True:  # uniform over the disc and the depth range, its norm within the bound
        across = reach.shift_mm * np.sqrt(rng.uniform()) * _unit(rng.uniform(0, 2 * np.pi))
        shift = np.r_[across, rng.uniform(-reach.depth_mm, reach.depth_mm)]
        if np.linalg.norm(shift) <= reach.shift_mm:
            words = (
                f"put back turned {turn_deg:+.1f}° about z, tilted {tilt_deg:.1f}°, shifted"
                f" {np.linalg.norm(shift):.2f} mm"
            )
            return R, shift, words


def _unit(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad), np.sin(angle_rad)])


def _in_view(shape: str, pose: Sequence[float]) -> bool:
    model = procedural_sample(shape)
    return visible_margin_mm(model, T_oct_sample=pose_to_T(pose)) >= _IN_VIEW_MARGIN_MM


def random_putback_trials(
    n: int, *, seed: int = 0, shapes: Sequence[str] = DOMAIN_SHAPES, reach: Reach = Reach()
) -> list[Trial]:
    """``n`` trials over ``shapes`` in turn (each as often, give or take one), drawn from
    ``seed``; a draw whose reference or put-back leaves the field of view is drawn again
    (within reach means in view too: the ``offset`` set is the one partly out of it)."""
    unknown = sorted(set(shapes) - set(DOMAIN_SHAPES))
    if unknown or not shapes:
        raise ValueError(
            f"--shapes takes names among {', '.join(DOMAIN_SHAPES)}, not {', '.join(unknown)}"
        )
    rng = np.random.default_rng([seed, 24])
    trials = []
    for i in range(n):
        shape = shapes[i % len(shapes)]
        base = Trial(
            test=i + 1,
            sample=shape,
            lambda_t=_LAMBDA_T,
            lambda_r=_LAMBDA_R,
            initial_pose=_ZERO,
            reference_pose=_ZERO,
        )
        while True:
            reference = _reference(rng)
            turn, shift, words = _put_back(rng, reach)
            trial = put_back_trial(
                base, test=i + 1, reference=reference, turn=turn, shift_mm=shift, note=words
            )
            if _in_view(shape, trial.reference()) and _in_view(shape, trial.initial_pose):
                break
        trials.append(trial)
    return trials
