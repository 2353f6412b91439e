"""A job's end, how close (issue 23, point 2): the ``settled`` verdict, where a run stopped at
its estimate's noise floor above the requested tolerance and the 95 % bound of its last scans
(``trace_bound.records_bound``, from its trace) says how close the sample is; and the bound a
``converged`` verdict must be vouched for by.

``settled`` replaces a ``stalled`` failure only where all of these hold, else the job fails
as before: at least ``MIN_SCANS`` accepted scans on the reference's grid; the series was not
still changing (``bound.still_changing``: no drift, no jump, no robot that does not follow:
its commanded steps, not made, would show as a drift); and the bound within
``MAX_BOUND_TOLERANCES`` tolerances (beyond, "back within" says nothing a person could use).
An estimate that is not zero at the end is no reason to fail: a dead-beat step passes the
last scan's noise into the pose, and the bound covers it. A diverging or
oscillating run, a run whose scans matched nothing, never reaches this test.

A ``converged`` must be vouched for by its own bound (``vouches``: within
``CONVERGED_BOUND_TOLERANCES`` tolerances, whatever the method): else the loop takes up to
``EXTRA_SCANS`` more scans at rest (the bound narrows with them; a scan beyond the tolerance
breaks the series, which goes on), and a bound still beyond ends the job ``settled`` with it,
or failed where it earns no settled.
"""

from __future__ import annotations

import dataclasses

from server.estimation.artefacts import TABLE_STILL_UM, table_moving
from server.servo.bound import EndBound
from server.servo.convergence import ServoStatus, remedy
from server.servo.params import PROMISED, JobState

__all__ = [
    "CONVERGED_BOUND_TOLERANCES",
    "EXTRA_SCANS",
    "MAX_BOUND_TOLERANCES",
    "MIN_SCANS",
    "EndBound",
    "Ended",
    "end_verdict",
    "settled_words",
    "too_few",
    "unsettled",
    "usable_tolerances",
    "vouches",
]

#: Fewest for a ``settled`` verdict: the still-changing test needs two halves of two.
MIN_SCANS = 4
#: A bound beyond this many tolerances is no verdict a person can use: the job fails.
MAX_BOUND_TOLERANCES = 10.0
#: A ``converged`` whose own 95 % bound lies beyond this many tolerances would claim what it
#: cannot vouch for (the bench counts a converged beyond 3x as a false success): the loop
#: takes up to ``EXTRA_SCANS`` more scans at rest (the bound narrows with them), and if it
#: still lies beyond, the job ends ``settled`` with its bound (or fails where the bound earns
#: no settled). Any method: ``pca`` at its 0.3° tolerance (PCA frames share a 0.5° bias no
#: scatter shows), ``pca+icp`` under vibration (a branch at 0.95 µm, 28.6 Hz converged truly
#: 0.171° off, its bound ±0.29°).
CONVERGED_BOUND_TOLERANCES = 3.0
#: Scans at rest a converged verdict may take for its bound to vouch for it.
EXTRA_SCANS = 2


@dataclasses.dataclass(frozen=True)
class Ended:
    """A verdict's end: the job's state and its words, and whether the words say its scans
    were too few to say how close (``unbounded``: the job then reports no bound figure either,
    ``followup.run_result``; a flag, not a phrase looked for in the words)."""

    state: JobState
    why: str
    unbounded: bool = False


def too_few(bound: EndBound | None) -> bool:
    """Whether ``bound`` rests on too few scans to say how close (under ``MIN_SCANS``)."""
    return bound is None or bound.n_scans < MIN_SCANS


def usable_tolerances(tol: tuple[float, float], *, method: str | None) -> tuple[float, float]:
    """The tolerances a bound is weighed against: each the larger of the job's and what
    ``method`` promises (``params.PROMISED``; the job's own where none is named)."""
    promised = next((p for m, p in PROMISED.items() if m == method), tol)
    return (max(tol[0], promised[0]), max(tol[1], promised[1]))


def unsettled(
    bound: EndBound | None, *, tol: tuple[float, float], method: str | None = None
) -> str | None:
    """Why ``bound`` earns no ``settled`` end, in words (None: it does; see the module). A
    tolerance tighter than ``method`` promises (``params.PROMISED``) is no reason: the bound
    is judged against the promise then (an outside tester's fly at 0.5 µm / 0.005°, truly
    1.2 µm and 0.01° off, its bound ±5.4 µm and ±0.04°: failed "beyond 10x the tolerance",
    where ±4.9 µm on another run had settled)."""
    if bound is None or too_few(bound):
        n = 0 if bound is None else bound.n_scans
        scans = "scan" if n == 1 else "scans"
        return f"{n} {scans} on the reference's grid to bound it: too few to say how close"
    said = (
        f"the 95 % bound of the last {bound.n_scans} scans: ±{1000 * bound.bound_t_mm:.0f} µm "
        f"and ±{bound.bound_r_deg:.2f}°"
    )
    if bound.changing is not None:
        return f"{said}, but {bound.changing}"
    usable = usable_tolerances(tol, method=method)
    if any(b > MAX_BOUND_TOLERANCES * u for b, u in zip(bound.judged, usable, strict=True)):
        what = "the tolerance" if usable == tol else f"what {method} promises"
        return f"{said}, beyond {MAX_BOUND_TOLERANCES:g}x {what}"
    return None


def settled_words(bound: EndBound | None, *, tol: tuple[float, float], method: str) -> str | None:
    """The reason of a ``settled`` end, where ``bound`` earns one (see the module); None: the
    job fails as before (``unsettled`` says why)."""
    if bound is None or unsettled(bound, tol=tol, method=method) is not None:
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
    if (table := bound.table_um) is not None and table_moving(table):
        # The table's motion, not the method, sets it: isolating the table is the remedy.
        return (
            f"{within}: what the table's motion leaves the estimate with {method}: the "
            f"platform read it moving {table:.1f} µm rms, a still table under "
            f"{TABLE_STILL_UM:g} µm); the tolerance {' and '.join(above)} is below what it can "
            "measure on this table: check the table's isolation from vibration to measure "
            "closer"
        )
    return (
        f"{within}: the estimate's floor with {method} on this sample); the tolerance "
        f"{' and '.join(above)} is below what it can measure{better}"
    )


def end_verdict(
    status: ServoStatus,
    why: str,
    *,
    bound: EndBound | None,
    tol: tuple[float, float],
    method: str,
    defined_deg: float = 0.0,
    defined_mm: float = 0.0,
    changed: bool = False,
    cause: str | None = None,
) -> Ended:
    """The job's end for a verdict ``status`` (``converged``, ``stalled``, ``diverging``,
    ``oscillating``) with its words ``why`` and the run's ``bound``: ``settled`` where a
    stall is the estimate's floor, or where a converged estimate's bound lies beyond
    ``CONVERGED_BOUND_TOLERANCES`` (and earns ``settled``); a failure with its remedy
    otherwise. ``defined_deg``: the rotation the estimate's change reading cannot define
    (``trace_bound.records_bound``): beyond the rotation's tolerance, no converged claims it;
    ``defined_mm``: the same for the translation; ``changed``: the sample changed since its
    reference (``vouches``); ``cause``: what leaves them undefined, in words (None: "its
    change"; ``ending.HIDDEN_CAUSE``: a cover's). A failure whose words say its scans were too few
    to say how close is ``unbounded``."""
    settled = settled_words(bound, tol=tol, method=method)
    if status == "converged" and (defined_deg > tol[1] or defined_mm > tol[0]):
        state, said = _undefined(
            bound, why, defined=(defined_mm, defined_deg), tol=tol, cause=cause or "its change"
        )
        return Ended(state, said, unbounded=state == JobState.FAILED and bound is None)
    if status == "converged":
        if vouches(bound, tol=tol, changed=changed):
            return Ended(JobState.CONVERGED, why)
        claim = (
            f"its estimates met the tolerance: {why}; but its own 95 % bound lies beyond "
            f"{CONVERGED_BOUND_TOLERANCES:g}x it"
        )
        if settled is not None:
            return Ended(JobState.SETTLED, f"{settled} ({claim})")
        return Ended(
            JobState.FAILED,
            f"{claim} ({unsettled(bound, tol=tol, method=method)}); "
            f"{remedy('stalled', method=method)}",
            unbounded=too_few(bound),
        )
    if status == "stalled":
        if settled is not None:
            return Ended(JobState.SETTLED, f"{settled} ({why})")
        why = f"{why} ({unsettled(bound, tol=tol, method=method)})"
        return Ended(JobState.FAILED, f"{why}; {remedy(status, method=method)}", too_few(bound))
    return Ended(JobState.FAILED, f"{why}; {remedy(status, method=method)}")


def _undefined(
    bound: EndBound | None,
    why: str,
    *,
    defined: tuple[float, float],
    tol: tuple[float, float],
    cause: str,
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
    said = f"its estimates met the tolerance ({why}), but {cause} leaves {what}, beyond " + (
        f"the tolerance {tol[1]:g}°"
        if defined_mm <= tol[0]
        else f"the tolerances {1000 * tol[0]:g} µm and {tol[1]:g}°"
    )
    bounds = None if bound is None else bound.judged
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
        if bound is None or bound.changing is not None:
            more = "" if bound is None else f" ({bound.changing})"
            return JobState.FAILED, f"{said}, and its last scans give no bound to settle on{more}"
        return JobState.FAILED, (  # a bound, reported: too wide to settle on, said so
            f"{said}, and the 95 % bound of its last {bound.n_scans} scans with what {cause} "
            f"leaves undefined, ±{bound.bound_r_deg:.2f}° and ±{1000 * bound.bound_t_mm:.0f} µm, "
            f"lies beyond {MAX_BOUND_TOLERANCES:g}x the tolerance and it: too wide to settle on"
        )
    return JobState.SETTLED, (
        f"back within ±{bound.bound_r_deg:.2f}° and ±{1000 * bound.bound_t_mm:.0f} µm (the "
        f"95 % bound of the last {bound.n_scans} scans, with what {cause} leaves "
        f"undefined): {said}"
    )


def vouches(bound: EndBound | None, *, tol: tuple[float, float], changed: bool = False) -> bool:
    """Whether ``bound`` vouches for a converged verdict: each part within
    ``CONVERGED_BOUND_TOLERANCES`` of its tolerance (a few scans within tolerance by chance
    say nothing of a bias they share, or of a vibration they saw). None: a run with no bound
    to tell (no scan on the reference's grid near the end) keeps its verdict. A ``changed``
    sample is weighed on the whole bound, the reference's shared draw in it: its reference
    no longer matches its surface, so that draw is no calibration's small term (combined
    test 1, cut, shrunk and flattened: ±0.275° without it vouched a 0.1° verdict truly
    0.345° off; the whole ±0.361° held)."""
    if bound is None:
        return True
    bounds = (bound.bound_t_mm, bound.bound_r_deg) if changed else bound.judged
    return all(bounds[i] <= CONVERGED_BOUND_TOLERANCES * tol[i] for i in (0, 1))
