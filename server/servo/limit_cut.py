"""A stall the robot's limits made, told as such (the seventh session's turned domain run,
test 10: a fly put back turned 29.9° whose correction ended 0.07° beyond the hexapod's W
travel of ±30°; every step after it was cut to 0.7-0.8 % of the commanded, and the job ended
``settled`` in words that blamed "the estimate's floor").

Where the steps of a stall were mostly cut by the workspace or the safety envelope
(``limit_cut``: at least ``CUT_SHARE`` of the last ``trace_bound.MAX_SCANS`` used scans' steps
left under ``CUT_SCALE`` of the commanded, and the next step still crossing them) and its
scans put the sample beyond the tolerance, the estimate's floor is not what stopped it: the
job fails in those words (which limit, how much of the steps was left, how close its scans
put the sample) with the ``replace_sample`` remedy a hand can follow (``centring``): the
sample turned and shifted on its mount so that the robot finishes the correction nearer the
centre of its range, with room both ways for a hand's error. A verdict never rests on a cut
step: a stall whose scans read the sample within the tolerance is left to ``settle``.

The fast strategy's stalled verification ends so (``ending.command_end``), and the paper
strategy's run at ``max_iterations`` (its stall test judges no window of shortened steps:
``ending.iterations_end``); a run with no step left at all (``ending``'s "the next step would
leave …") offers the same re-placement: by what is left of the correction alone, a hand would
leave the robot at the same limit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from server.devices.interfaces import DeviceError
from server.estimation.free_reading import FreeReading
from server.geometry.hexapod_pose import T_from_q
from server.geometry.transforms import (
    FloatArray,
    invert_T,
    make_T,
    pose_error,
    rotation_from_theta_u,
)
from server.servo.bound import EndBound
from server.servo.fast_words import NOISIER_WORDS
from server.servo.moves import MoveLimiter
from server.servo.reach import Replacement
from server.servo.records import IterationRecord
from server.servo.told import told_error
from server.servo.trace_bound import MAX_SCANS

__all__ = ["CENTRING", "CUT_SCALE", "CUT_SHARE", "LimitCut", "centring", "cut_end", "limit_cut"]

#: A step left under this share of the commanded one by the limits is a cut step.
CUT_SCALE = 0.5
#: A stall is the limits' where at least this share of its steps were cut (two at least).
CUT_SHARE = 0.5
#: The share of the way from where the robot stands to the centre of its range that a hand's
#: re-placement gives it back: halfway, so that the next job's correction (its own envelope
#: around where it starts) has room either way for a hand's 5° and 0.5 mm.
CENTRING = 0.5


@dataclasses.dataclass(frozen=True)
class LimitCut:
    """The steps of a stall that the robot's limits cut."""

    crossed: str
    """The limits the next step crosses, in words (``MoveLimiter.crossed_words``)."""
    left: tuple[float, ...]
    """The share of the commanded step each cut step kept."""
    steps: int
    """The stall's steps judged (the last used scans' made ones)."""

    def words(self) -> str:
        """ "the robot's limits cut 7 of its last 7 steps to 0.8 % of the commanded in median
        (0.7-0.8 %): the next would leave …"."""
        median, lo, hi = (100.0 * f(self.left) for f in (np.median, min, max))
        spread = "" if f"{lo:.1f}" == f"{hi:.1f}" else f" ({lo:.1f}-{hi:.1f} %)"
        return (
            f"the robot's limits cut {len(self.left)} of its last {self.steps} steps to "
            f"{median:.1f} % of the commanded in median{spread}: the next would leave "
            f"{self.crossed}"
        )


def cut_end(
    records: Sequence[IterationRecord],
    limiter: MoveLimiter,
    *,
    T_oct_sample: FloatArray,
    v_o: FloatArray,
    omega_o: FloatArray,
    error: FloatArray,
    last_made: bool,
    why: str,
    bound: EndBound | None,
    tol: tuple[float, float],
    free: FreeReading | None = None,
) -> tuple[str, Replacement] | None:
    """A stall the robot's limits made (``limit_cut``; ``why``: the verdict's own words)
    with its scans beyond the tolerance (``short_of``): the job's reason and the remedy that
    re-places the sample nearer the centre of the robot's range (``centring``); None: not
    one, or the hexapod's pose could not be read (the verdict's own words then stand)."""
    if not short_of(bound, error, tol=tol):
        return None
    try:
        cut = limit_cut(
            records,
            limiter,
            T_oct_sample=T_oct_sample,
            v_o=v_o,
            omega_o=omega_o,
            last_made=last_made,
        )
        if cut is None:
            return None
        hand = centring(limiter, T_oct_sample=T_oct_sample, error=error, why=cut.crossed, free=free)
    except DeviceError:
        return None
    return cut_words(cut, why=why, bound=bound, error=error, tol=tol, hand=hand), hand


def limit_cut(
    records: Sequence[IterationRecord],
    limiter: MoveLimiter,
    *,
    T_oct_sample: FloatArray,
    v_o: FloatArray,
    omega_o: FloatArray,
    last_made: bool,
) -> LimitCut | None:
    """Whether the limits cut the steps of the stall that ``records`` end with (see the
    module), the next step being the twist ``(v_o, ω_o)`` (mm/s, rad/s, oct frame) from
    ``T_oct_sample``; ``last_made``: whether the last record's step was made (not where the
    verdict came with it). A step of zero (a held scan, a verdict's) is no step."""
    made = list(records) if last_made else list(records[:-1])
    used = [r for r in made if not (r.rejected or r.failed_scan or r.bringing_in)]
    left = [r.step_scale for r in used[-MAX_SCANS:] if r.step_scale > 0.0]
    cut = tuple(s for s in left if s < CUT_SCALE)
    if len(cut) < max(2, CUT_SHARE * len(left)):
        return None
    crossed = limiter.crossed_words(T_oct_sample, v_o, omega_o)
    return None if crossed is None else LimitCut(crossed=crossed, left=cut, steps=len(left))


def short_of(bound: EndBound | None, error: FloatArray, *, tol: tuple[float, float]) -> bool:
    """Whether the stall's scans put the sample beyond the tolerance: their bound's estimate
    (the last scan's error without one). Within it, the cut steps did not stop the job."""
    if bound is not None:
        t_mm, r_deg = bound.t_mm, bound.r_deg
    else:
        e = np.asarray(error, dtype=np.float64)
        t_mm, r_deg = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
    return t_mm > tol[0] or r_deg > tol[1]


def centring(
    limiter: MoveLimiter,
    *,
    T_oct_sample: FloatArray,
    error: FloatArray,
    why: str,
    free: FreeReading | None = None,
) -> Replacement:
    """The re-placement by hand after which the robot finishes the correction ``error``
    (reference − current, mm x3, deg x3) from ``T_oct_sample`` with its axes ``CENTRING`` of
    the way back to the centre of their range: the sample turned on its mount by what is
    left of its correction and by the robot's own turn from there to here, about the scanner's
    z, and shifted across by the same (a hand does not tilt it or lift it: the robot keeps
    those). Through the controller's hand-eye estimate: a hand's 5° and 0.5 mm are coarser.
    ``free``: the estimate's DoF its reference's shape leaves undetermined, which a hand is
    never asked to turn or shift (``told``)."""
    hexapod = limiter.hexapod
    q = np.asarray(hexapod.q(), dtype=np.float64)
    limits = hexapod.limits
    centre = 0.5 * (np.asarray(limits.q_min) + np.asarray(limits.q_max))
    q_aim = q + CENTRING * (centre - q)
    pivot = np.asarray(hexapod.pivot_mm, dtype=np.float64)
    # The platform's motion from q_aim to q (base frame), in the scanner's frame.
    B_base = T_from_q(q, pivot_mm=pivot) @ invert_T(T_from_q(q_aim, pivot_mm=pivot))
    B = limiter.T_oct_base @ B_base @ invert_T(limiter.T_oct_base)
    e = told_error(error, free)
    R = np.asarray(T_oct_sample, dtype=np.float64)[:3, :3]
    T_reference = make_T(rotation_from_theta_u(np.deg2rad(e[3:])) @ R, T_oct_sample[:3, 3] + e[:3])
    # Placed at B·T_reference, the robot's move from q to q_aim (B⁻¹) takes it to the reference.
    away = pose_error(B @ T_reference, T_oct_sample) - e
    rotation = e[3:] + np.array([0.0, 0.0, away[5]])
    translation = e[:3] + np.array([away[0], away[1], 0.0])
    return Replacement(rotation_deg=rotation, translation_mm=translation, why=why)


def cut_words(
    cut: LimitCut,
    *,
    why: str,
    bound: EndBound | None,
    error: FloatArray,
    tol: tuple[float, float],
    hand: Replacement,
) -> str:
    """A limit-cut stall's reason: the cut, how close the scans put the sample, that the
    limits stopped it, not the estimate (``why``: the verdict's own words, less the blame
    on the estimate's noise), and the remedy."""
    e = np.asarray(error, dtype=np.float64)
    if bound is not None:
        close = (
            f"its last {bound.n_scans} scans put the sample {1000 * bound.t_mm:.1f} µm and "
            f"{bound.r_deg:.3f}° off (95 % bound ±{1000 * bound.bound_t_mm:.0f} µm and "
            f"±{bound.bound_r_deg:.2f}°)"
        )
    else:
        t_um, r_deg = 1000 * float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
        close = f"its last scan put the sample {t_um:.1f} µm and {r_deg:.3f}° off"
    stalled = why.removesuffix(NOISIER_WORDS)
    return (
        f"{cut.words()}; {close}, beyond the tolerance {1000 * tol[0]:g} µm and {tol[1]:g}°: "
        f"the robot's limits stopped it, not the estimate ({stalled}); re-mount it by hand "
        f"nearer the centre of the robot's range ({hand.words()}), then start again"
    )
