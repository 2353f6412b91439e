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
oscillating run, a run whose scans matched nothing, never reaches this test.

A ``converged`` must be vouched for by its own bound (``vouches``: within
``CONVERGED_BOUND_TOLERANCES`` tolerances, whatever the method): else the loop takes up to
``EXTRA_SCANS`` more scans at rest (the bound narrows with them; a scan beyond the tolerance
breaks the series, which goes on), and a bound still beyond ends the job ``settled`` with it,
or failed where it earns no settled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from server.estimation.observability import FreeReading
from server.geometry.transforms import FloatArray
from server.servo.bound import EndBound, end_bound
from server.servo.convergence import ServoStatus, remedy
from server.servo.params import JobState
from server.servo.records import IterationRecord

__all__ = [
    "AXIS_COVERAGE",
    "CONVERGED_BOUND_TOLERANCES",
    "EXTRA_SCANS",
    "HELD_ROLL_BIAS_DEG",
    "MAX_BOUND_TOLERANCES",
    "MAX_SCANS",
    "MIN_SCANS",
    "UNSEEN_BIAS",
    "EndBound",
    "end_state",
    "held_bias",
    "records_bound",
    "settled_words",
    "vouches",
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
#: Per method, the error (mm, deg) that repeats from scan to scan, so that no scatter shows
#: it, added to the bound: measured against the simulator's truth at ``rig`` realism, the
#: largest excess of the true error over the bound without it. ``pca``: the paper's trials
#: with the paper's strategy, half preset: 45 µm (the flies, tests 4 and 7: 49 and 64 µm
#: off within ±38 and ±44 µm; 22.5 µm in the two runs before) and 0.52° (the ant's roll,
#: test 9 at the full preset: 0.936° off within ±0.42° without it, the fifth session; the
#: branch's roll about its long axis 0.41° before). The translation's is the rim one
#: session sees and the other not, about a lateral pitch: the fly and the branch exactly at
#: their reference pose read 33-41 µm off along their long axis at the half preset's 40 µm
#: pitch, 7-18 µm at the full's 20 (the paper's own PCA accuracy, 52 ± 30 µm and 0.41 ±
#: 0.16° per component, has the same size). ``pca+icp``: the paper's trials, fast strategy,
#: full preset: 2.0 µm (the branch: 3.6 µm off where its scans said 0.3 µm) and none in
#: rotation; 0.2 µm on the six built-in sets' others.
UNSEEN_BIAS: dict[str, tuple[float, float]] = {"pca": (0.045, 0.52), "pca+icp": (0.003, 0.01)}
#: ``pca``'s grows with the lateral pitch beyond the half preset's, where it was measured
#: (its rim error is about a pitch): the quarter grid's 80 µm, twice (the branch of TABLE II
#: test 3 there, 1.55° off within a bound of ±1.05° at the half's figure).
PCA_BIAS_PITCH_UM = 40.0
#: The roll axis fit's rms (``FreeDof.axis_rms_deg``) times this is its 95 % bound against
#: the truth (``held_bias``): on the domain run's 16 core references (seed 1, half grid) the
#: refined axis lay 0.02-0.32° off the mesh's, 0.2-3.1x its rms (one lying core 1.09°, 11x).
AXIS_COVERAGE = 3.0
#: An untold roll held at the reference's (a core's about its axis): the error of the rest
#: that repeats from scan to scan, no scatter shows and the whole covariance carried through
#: the hold (``_held_std``) does not hold, (deg) along the beam and, added by how far the
#: axis lies across it, across: measured on the domain run's cores (seed 1, half, fast, with
#: the whole covariance): the lying cores' true error beyond that bound by up to 0.042°
#: (about z: the half-seen side turns with the roll), the standing ones' by 0.005° (turned
#: 26-30°: holding about an axis 0.045° off the mesh's tilts the rest by ~0.02°).
HELD_ROLL_BIAS_DEG = (0.01, 0.04)


#: Per method, one scan's variance as k² times its estimator's own σ² and the degrees of
#: freedom that calibration is worth (``bound._pooled``: pooled with the series' own scatter;
#: none: the scatter alone, on its n − 1, which at the fast strategy's 2-5 scans on the
#: reference's grid gave a bound 4x the true error in median). ``pca+icp``: the scatter of
#: each run's estimates of its end over its σ² (``pose_std``, the residuals'): ~1 at
#: ``ideal`` (the branch at the quarter grid: 0.02° against 0.021°), 1.3-27 per sample and
#: axis at ``rig`` (two artefact soaks, 296 runs with a bound; vibration and the fly's pitch
#: show as a floor of 0.01-0.04° no σ counts, the branch's and the fly's ratio 4-6): k² = 6,
#: worth 4 degrees, the series' own scatter the rest. On the soaks' traces 288 of 296 held
#: (k² = 3 on 4 with a reference share of 0.4 held 292 but put the quiet branch of
#: tests/bench at ±0.06°, 3x its 0.02°; k² = 2 on 2 held 287 and left the soak's one FALSE
#: converged, an ant 0.157° off, at ±0.143°: now ±0.168°).
SCATTER_PRIOR: dict[str, tuple[float, float]] = {"pca+icp": (6.0, 4.0)}
#: Per method, the share of one scan's variance that the reference's own error adds to the
#: mean's, which no averaging removes. ``pca``: a PCA frame against the reference's (1: one
#: scan's whole). ``pca+icp``: 1/k², the reference's own σ² in the calibrated k²σ²: it is one
#: scan of the same kind, registered once, and every estimate of the job is taken against
#: that one draw, so that no scatter shows it and no number of scans averages it away. At 0,
#: the six built-in sets (half, fast) missed where the scans agreed: the branch's roll about
#: its long axis, the DoF with the largest σ, truly 0.093° (turned 3: bound 0.080°) and
#: 0.104° (offset 3: 0.106°) off where its scans said 0.003° and 0.023°; with it, 51 of 51
#: held on those traces (tests/servo/test_bound_reference.py).
REFERENCE_SHARE: dict[str, float] = {"pca": 1.0, "pca+icp": 1.0 / SCATTER_PRIOR["pca+icp"][0]}
#: Methods whose reference share is one draw every scan of the job shares (ICP registers every
#: scan on the one reference cloud): it widens the bound reported, but no verdict weighs it
#: (``EndBound.judged``): it is the same in every scan, so more scans at rest do not narrow
#: it, it cannot make a drift significant, and it says nothing of whether the series
#: settled. Weighed, it widened the paper strategy's 2 µm / 0.02° job, truly 0.2 µm / 0.008°
#: off, to ±0.07° beyond its 3x and a 0.4 µm drift then ended it failed
#: (tests/devices/test_pi_hexapod.py's closed loop). ``pca`` is not one: its frames move with
#: the pose, so its reference's frame error is no constant draw, and its verdicts (and
#: ``UNSEEN_BIAS``) were measured with that share weighed.
SHARED_DRAW: frozenset[str] = frozenset({"pca+icp"})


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
    pitch_um: float | None = None,
    frame_deg2: FloatArray | None = None,
    rim_mm: float | None = None,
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
    sample's, ``quality.translation_defined_mm``); ``pitch_um``: the reference grid's lateral
    pitch (``PCA_BIAS_PITCH_UM``); ``frame_deg2``: ``pca``'s frame error that repeats at one
    pose (``pca_frame.frame_repeat_deg2``); ``rim_mm``: ``pca``'s centroid error from the rim
    its sessions see differently, as a registration measured it at the end
    (``pca_rim.rim_error_mm``): the translation's bias where it exceeds the prior for it."""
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
            std = np.asarray(r.pose_std, dtype=np.float64)
            cov = None if r.pose_cov is None else np.asarray(r.pose_cov, dtype=np.float64)
            stds.append(std if free is None else _held_std(free, y, std, cov))
        if len(finals) >= MAX_SCANS:
            break
    if not finals:
        return None
    bias = UNSEEN_BIAS.get(method, (0.0, 0.0))
    if method == "pca" and pitch_um is not None:
        k = max(1.0, pitch_um / PCA_BIAS_PITCH_UM)
        bias = (k * bias[0], k * bias[1])
    if method == "pca" and rim_mm is not None:  # plus the registration's own unseen error
        bias = (max(bias[0], rim_mm + UNSEEN_BIAS["pca+icp"][0]), bias[1])
    held = (0.0, 0.0) if free is None else held_bias(free)
    all_std = len(stds) == len(finals)
    return end_bound(
        finals[::-1],
        moved=moveds[::-1],
        stds=stds[::-1] if all_std else None,
        bias=(bias[0] + held[0], bias[1] + held[1]),
        defined=(defined_mm, defined_deg),
        reference_share=REFERENCE_SHARE.get(method, 1.0),
        shared_draw=method in SHARED_DRAW,
        prior=SCATTER_PRIOR.get(method) if all_std else None,
        repeat_deg2=frame_deg2,
        tol=tol,
    )


def held_bias(free: FreeReading) -> tuple[float, float]:
    """What holding or reading each free roll may tilt (deg) and shift (mm) the rest, beyond
    any scatter. A roll the fit tells (read, ±``FreeReading.widths``): about an axis δ off
    the truth's (its line d off), a reading ψ off turns the rest by 2 sin(ψ/2) δ and moves
    it by 2 sin(ψ/2) d; δ, d: the axis fit's own rms (``FreeDof.axis_rms_deg``,
    ``line_rms_mm``) times ``AXIS_COVERAGE``. An untold roll, held at the reference's:
    ``HELD_ROLL_BIAS_DEG``, by how far its axis lies across the beam (see there)."""
    mm = deg = 0.0
    told = free.resolved or (False,) * len(free.widths)
    R = free.observability.T_reference[:3, :3]
    for dof, width, fit in zip(free.observability.free, free.widths, told, strict=True):
        if not dof.rotation:
            continue
        if fit:
            chord = 2.0 * math.sin(math.radians(float(width)) / 2.0) * AXIS_COVERAGE
            deg += chord * dof.axis_rms_deg
            mm += chord * dof.line_rms_mm
            continue
        across = float(np.linalg.norm(np.cross(R @ dof.axis, [0.0, 0.0, 1.0])))
        along_deg, across_deg = HELD_ROLL_BIAS_DEG
        deg += along_deg + across_deg * min(across, 1.0)
    return mm, deg


def _held_std(
    free: FreeReading, y: FloatArray, std: FloatArray, cov: FloatArray | None = None
) -> FloatArray:
    """A scan's std (6,) without the DoF its reference leaves free, as the estimate is
    (``Observability.split``, linearised at ``y``): a core's roll, loosely held by its
    residuals, says nothing of the parts its shape tells. With the scan's whole covariance
    ``cov`` (6, 6), carried whole: the roll's variance lies along the free direction, which
    the split takes out (the axes' std alone spread it over the tilts beside it: a core's
    ±0.15-0.47° bound, truly 0.03-0.1° off)."""
    split = free.observability.split
    base = split(y)[0]
    columns = []
    for k in range(6):
        h = max(float(std[k]), 1e-6)
        step = np.zeros(6)
        step[k] = h
        columns.append((split(y + step)[0] - base) / h)
    jac = np.stack(columns, axis=1)
    if cov is not None and cov.shape == (6, 6) and np.all(np.isfinite(cov)):
        return np.asarray(np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0)), dtype=np.float64)
    return np.asarray(np.sqrt((jac**2) @ (std**2)), dtype=np.float64)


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
    if any(b > MAX_BOUND_TOLERANCES * t for b, t in zip(bound.judged, tol, strict=True)):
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
    changed: bool = False,
) -> tuple[JobState, str]:
    """The job's end for a verdict ``status`` (``converged``, ``stalled``, ``diverging``,
    ``oscillating``) with its words ``why`` and the run's ``bound``: ``settled`` where a
    stall is the estimate's floor, or where a converged estimate's bound lies beyond
    ``CONVERGED_BOUND_TOLERANCES`` (and earns ``settled``); a failure with its remedy
    otherwise. ``defined_deg``: the rotation the estimate's change reading cannot define
    (``records_bound``): beyond the rotation's tolerance, no converged claims it;
    ``defined_mm``: the same for the translation; ``changed``: the sample changed since its
    reference (``vouches``)."""
    settled = settled_words(bound, tol=tol, method=method)
    if status == "converged" and (defined_deg > tol[1] or defined_mm > tol[0]):
        return _undefined(bound, why, defined=(defined_mm, defined_deg), tol=tol)
    if status == "converged":
        if vouches(bound, tol=tol, changed=changed):
            return JobState.CONVERGED, why
        claim = (
            f"its estimates met the tolerance: {why}; but its own 95 % bound lies beyond "
            f"{CONVERGED_BOUND_TOLERANCES:g}x it"
        )
        if settled is not None:
            return JobState.SETTLED, f"{settled} ({claim})"
        return (
            JobState.FAILED,
            f"{claim} ({unsettled(bound, tol=tol)}); {remedy('stalled', method=method)}",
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
        more = "" if bound is None or bound.changing is None else f" ({bound.changing})"
        return JobState.FAILED, f"{said}, and its last scans give no bound to settle on{more}"
    return JobState.SETTLED, (
        f"back within ±{bound.bound_r_deg:.2f}° and ±{1000 * bound.bound_t_mm:.0f} µm (the "
        f"95 % bound of the last {bound.n_scans} scans, with what its change leaves "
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
