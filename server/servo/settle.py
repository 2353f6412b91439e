"""A job's end, how close (issue 23, point 2): the 95 % bound of its last scans from its trace
(``bound.end_bound``), and the ``settled`` verdict: where a run stopped at its estimate's noise
floor above the requested tolerance, the bound says how close the sample is.

``settled`` replaces a ``stalled`` failure only where all of these hold, else the job fails
as before: at least ``MIN_SCANS`` accepted scans on the reference's grid; the series was not
still changing (``bound.still_changing``: no drift, no jump, no robot that does not follow:
its commanded steps, not made, would show as a drift); and the bound within
``MAX_BOUND_TOLERANCES`` tolerances (beyond, "back within" says nothing a person could use).
An estimate that is not zero at the end is no reason to fail: a dead-beat step passes the
last scan's noise into the pose, and the bound covers it. A diverging or
oscillating run, a run whose scans matched nothing, never reaches this test. A
``converged`` ends ``settled`` too where it claims what its method cannot measure
(``CONVERGED_BOUND_TOLERANCES``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from server.estimation.observability import FreeReading
from server.geometry.transforms import FloatArray
from server.servo.bound import EndBound, end_bound
from server.servo.convergence import ServoStatus, remedy
from server.servo.params import JobState
from server.servo.records import IterationRecord

__all__ = [
    "CONVERGED_BOUND_TOLERANCES",
    "MAX_BOUND_TOLERANCES",
    "MAX_SCANS",
    "MIN_SCANS",
    "UNSEEN_BIAS",
    "EndBound",
    "end_state",
    "records_bound",
    "settled_words",
]

#: The last scans the bound is made from, at most (the stall test's recent window).
MAX_SCANS = 10
#: Fewest for a ``settled`` verdict: the still-changing test needs two halves of two.
MIN_SCANS = 4
#: A scan whose correction since (the steps after it) is beyond this many tolerances is left
#: out, and those before it: what it tells of the end is mostly how well the robot followed
#: (a 1° calibration error turns a 0.5 mm correction 9 µm off), not the estimate's floor.
MAX_STEP_TOLERANCES = 5.0
#: A bound beyond this many tolerances is no verdict a person can use: the job fails.
MAX_BOUND_TOLERANCES = 10.0
#: A ``converged`` by a method whose unseen bias alone exceeds the tolerance, and whose own
#: 95 % bound lies beyond this many tolerances, would claim what it cannot vouch for (the
#: bench counts a converged beyond 3x as a false success): it ends ``settled`` with its bound
#: instead (``pca`` at its 0.3° tolerance: PCA frames share a 0.5° bias no scatter shows).
CONVERGED_BOUND_TOLERANCES = 3.0
#: Per method, the error (mm, deg) that repeats from scan to scan, so that no scatter shows
#: it, added to the bound: measured against the simulator's truth at ``rig`` realism, the
#: largest excess of the true error over the bound without it. ``pca``: the paper's trials
#: with the paper's strategy, half preset, two runs: 22.5 µm and 0.41° (the branch's roll
#: about its long axis; the put-back sample's PCA frame sits up to 40 µm off its
#: reference's while its scans scatter by 5-8 µm; the paper's own PCA accuracy, 52 ± 30 µm
#: and 0.41 ± 0.16° per component, has the same size). ``pca+icp``: the paper's trials, fast
#: strategy, full preset: 2.0 µm (the branch: 3.6 µm off where its scans said 0.3 µm) and
#: none in rotation; 0.2 µm on the six built-in sets' others.
UNSEEN_BIAS: dict[str, tuple[float, float]] = {"pca": (0.025, 0.5), "pca+icp": (0.003, 0.01)}


def _used(record: IterationRecord) -> bool:
    """An estimate the loop servoed by (accepted, matched, not bringing the sample in)."""
    return not (record.rejected or record.failed_scan or record.bringing_in)


def _on_grid(pattern: str | None, own: str) -> bool:
    """A scan on the reference's grid: its pattern or a window of it (``full@i0,j0``)."""
    return pattern is None or pattern.split("@")[0] == own


def records_bound(
    records: Sequence[IterationRecord],
    *,
    dt_s: float,
    own_pattern: str,
    tol: tuple[float, float] | None = None,
    free: FreeReading | None = None,
    method: str = "pca+icp",
    defined_deg: float = 0.0,
    defined_mm: float = 0.0,
) -> EndBound | None:
    """The bound of a run's end from its trace: the last ``MAX_SCANS`` used scans on the
    reference's grid (back to the last coarse one), each moved to the end by the steps
    commanded after it (−twist·Δt·scale: the error's change). ``free``: the last estimate's
    DoF its reference's shape leaves undetermined: left out (``Observability.split``), as
    the tolerances leave them out. ``tol``: the tolerances (mm, deg), for
    ``MAX_STEP_TOLERANCES``. ``method``: the estimator's, for its ``UNSEEN_BIAS``.
    ``defined_deg``: how far the last estimate's own change reading says its rotation may
    sit from the rigid fit of all the material (``quality.rotation_defined_deg``), added
    to the rotation's bias; ``defined_mm``: the same for its translation (a deformed
    sample's, ``quality.translation_defined_mm``)."""
    moved = np.zeros(6)
    finals: list[FloatArray] = []
    moveds: list[FloatArray] = []
    stds: list[FloatArray] = []
    for r in reversed(records):
        if not _on_grid(r.pattern, own_pattern):
            break  # a coarse scan: before the verification began
        moved = moved - np.asarray(r.sample_twist, dtype=np.float64) * dt_s * r.step_scale
        if tol is not None and (
            float(np.linalg.norm(moved[:3])) > MAX_STEP_TOLERANCES * tol[0]
            or float(np.linalg.norm(moved[3:])) > MAX_STEP_TOLERANCES * tol[1]
        ):
            break  # the approach: the robot's following, not the floor
        if not _used(r):
            continue
        y = np.asarray(r.error, dtype=np.float64) + moved
        finals.append(y if free is None else free.observability.split(y)[0])
        moveds.append(moved.copy())
        if r.pose_std is not None:
            stds.append(np.asarray(r.pose_std, dtype=np.float64))
        if len(finals) >= MAX_SCANS:
            break
    if not finals:
        return None
    bias = UNSEEN_BIAS.get(method, (0.0, 0.0))
    all_std = len(stds) == len(finals)
    return end_bound(
        finals[::-1],
        moved=moveds[::-1],
        stds=stds[::-1] if all_std else None,
        bias=(bias[0] + defined_mm, bias[1] + defined_deg),
        reference_share=1.0,
    )


def unsettled(bound: EndBound | None, *, tol: tuple[float, float]) -> str | None:
    """Why ``bound`` earns no ``settled`` end, in words (None: it does; see the module)."""
    if bound is None or bound.n_scans < MIN_SCANS:
        n = 0 if bound is None else bound.n_scans
        return f"{n} scans on the reference's grid to bound it: too few to say how close"
    said = (
        f"the 95 % bound of the last {bound.n_scans} scans: ±{1000 * bound.bound_t_mm:.0f} µm "
        f"and ±{bound.bound_r_deg:.2f}°"
    )
    if bound.changing is not None:
        return f"{said}, but {bound.changing}"
    bounds = (bound.bound_t_mm, bound.bound_r_deg)
    if any(b > MAX_BOUND_TOLERANCES * t for b, t in zip(bounds, tol, strict=True)):
        return f"{said}, beyond {MAX_BOUND_TOLERANCES:g}x the tolerance"
    return None


def settled_words(bound: EndBound | None, *, tol: tuple[float, float], method: str) -> str | None:
    """The reason of a ``settled`` end, where ``bound`` earns one (see the module); None: the
    job fails as before (``unsettled`` says why)."""
    if bound is None or unsettled(bound, tol=tol) is not None:
        return None
    bounds = (bound.bound_t_mm, bound.bound_r_deg)
    within = (
        f"back within ±{bound.bound_r_deg:.2f}° and ±{1000 * bound.bound_t_mm:.0f} µm (the "
        f"95 % bound of the last {bound.n_scans} scans"
    )
    above = [
        f"{1000 * tol[0]:g} µm" if i == 0 else f"{tol[1]:g}°" for i in (0, 1) if bounds[i] > tol[i]
    ]
    if not above:
        return f"{within}, within the tolerance, though no series of scans earned converged)"
    better = " — pca+icp would" if method == "pca" else ""
    return (
        f"{within}: the estimate's floor with {method} on this sample); the tolerance "
        f"{' and '.join(above)} is below what it can measure{better}"
    )


def end_state(
    status: ServoStatus,
    why: str,
    *,
    bound: EndBound | None,
    tol: tuple[float, float],
    method: str,
    defined_deg: float = 0.0,
    defined_mm: float = 0.0,
) -> tuple[JobState, str]:
    """The job's end for a verdict ``status`` (``converged``, ``stalled``, ``diverging``,
    ``oscillating``) with its words ``why`` and the run's ``bound``: ``settled`` where a
    stall is the estimate's floor, or where a converged estimate's bound lies beyond
    ``CONVERGED_BOUND_TOLERANCES`` (and earns ``settled``); a failure with its remedy
    otherwise. ``defined_deg``: the rotation the estimate's change reading cannot define
    (``records_bound``): beyond the rotation's tolerance, no converged claims it;
    ``defined_mm``: the same for the translation."""
    settled = settled_words(bound, tol=tol, method=method)
    if status == "converged" and (defined_deg > tol[1] or defined_mm > tol[0]):
        return _undefined(bound, why, defined=(defined_mm, defined_deg), tol=tol)
    if status == "converged":
        if settled is None or bound is None or not _overclaims(bound, tol, method=method):
            return JobState.CONVERGED, why
        return JobState.SETTLED, (
            f"{settled} (its estimates met the tolerance: {why}; but its own 95 % bound lies "
            f"beyond {CONVERGED_BOUND_TOLERANCES:g}x it)"
        )
    if status == "stalled":
        if settled is not None:
            return JobState.SETTLED, f"{settled} ({why})"
        why = f"{why} ({unsettled(bound, tol=tol)})"
    return JobState.FAILED, f"{why}; {remedy(status, method=method)}"


def _undefined(
    bound: EndBound | None,
    why: str,
    *,
    defined: tuple[float, float],
    tol: tuple[float, float],
) -> tuple[JobState, str]:
    """A converged verdict on a sample whose change leaves its pose defined only to
    ``defined`` (mm, deg), beyond a tolerance (issue 24, point 3: an uneven size change's
    turn; issue 23: a deformed sample's): ``settled`` with its bound, which carries that
    (its scans met the tolerance in a row: no ``MIN_SCANS`` needed to show they settled),
    else a failure (no bound a person could use)."""
    defined_mm, defined_deg = defined
    what = (
        f"the rotation defined only to ±{defined_deg:.2f}°"
        if defined_mm <= tol[0]
        else f"its pose defined only to ±{1000 * defined_mm:.0f} µm and ±{defined_deg:.2f}°"
    )
    said = f"its estimates met the tolerance ({why}), but its change leaves {what}, beyond " + (
        f"the tolerance {tol[1]:g}°"
        if defined_mm <= tol[0]
        else f"the tolerances {1000 * tol[0]:g} µm and {tol[1]:g}°"
    )
    bounds = None if bound is None else (bound.bound_t_mm, bound.bound_r_deg)
    # A drift its scans show, beyond their scatter but within the tolerances its last ones
    # met, says nothing of a bound that carries CONVERGED_BOUND_TOLERANCES of each more (a
    # deformed sample's: the fly's last 6 scans drifted 0.037° within its ±0.9°).
    carried = all(d >= CONVERGED_BOUND_TOLERANCES * t for d, t in zip(defined, tol, strict=True))
    if (
        bound is None
        or bounds is None
        or (bound.changing is not None and not carried)
        # the scatter judged, not the figure the change leaves undefined (carried whole)
        or bounds[0] > MAX_BOUND_TOLERANCES * tol[0] + defined_mm
        or bounds[1] > MAX_BOUND_TOLERANCES * tol[1] + defined_deg
    ):
        more = "" if bound is None or bound.changing is None else f" ({bound.changing})"
        return JobState.FAILED, f"{said}, and its last scans give no bound to settle on{more}"
    return JobState.SETTLED, (
        f"back within ±{bound.bound_r_deg:.2f}° and ±{1000 * bound.bound_t_mm:.0f} µm (the "
        f"95 % bound of the last {bound.n_scans} scans, with what its change leaves "
        f"undefined): {said}"
    )


def _overclaims(bound: EndBound, tol: tuple[float, float], *, method: str) -> bool:
    """Whether a converged verdict claims what ``method`` cannot measure: on a part whose
    unseen bias alone exceeds its tolerance, ``bound`` beyond ``CONVERGED_BOUND_TOLERANCES``
    of it (a few scans' scatter within tolerance by chance says nothing of a bias they
    share)."""
    bias = UNSEEN_BIAS.get(method, (0.0, 0.0))
    bounds = (bound.bound_t_mm, bound.bound_r_deg)
    return any(bias[i] > tol[i] and bounds[i] > CONVERGED_BOUND_TOLERANCES * tol[i] for i in (0, 1))
