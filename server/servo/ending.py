"""How a run ends: how an accepted estimate's command ends the job (``command_end``: beyond
the robot's reach, the convergence verdict with its bound, or no step left), the run's final
error bound (``run_bound``, ``settle``), and a failed job's reason with what its last scan
showed (``with_artefacts``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from server.devices.interfaces import DeviceError
from server.estimation.estimator import PoseEstimate, change_words
from server.estimation.quality import (
    rotation_defined_deg,
    translation_defined_mm,
)
from server.geometry.transforms import FloatArray
from server.servo.convergence import remedy
from server.servo.cover_tilt import cover_tilt
from server.servo.covered import cover_name, cover_over, hidden_words
from server.servo.dim import DIM_SCANS, VERDICT_SCANS, Dimness, dim_end, dimness, unmatched_only
from server.servo.limit_cut import centring, cut_end
from server.servo.params import JobState, Method
from server.servo.pca_frame import cloud_repeat_deg2, frame_repeat_deg2
from server.servo.pca_rim import rim_error_mm
from server.servo.pooled import pooled_words
from server.servo.reach import Replacement
from server.servo.reach_words import (
    blanked_reach_words,
    flipped_reach_words,
    unmatched_tilt_words,
    unseen_reach_words,
)
from server.servo.settle import (
    EXTRA_SCANS,
    EndBound,
    Ended,
    end_verdict,
    usable_tolerances,
    vouches,
)
from server.servo.steps import Command, JobEnds, RunState, Seen
from server.servo.trace_bound import records_bound

#: The rotation a converged estimate cannot define where a cover it looked beneath (a liquid, a
#: coverslip) hid part of the reference's surface (matched under ``HIDDEN_MIN_MATCHED``): the
#: fit of what is left turns about the beam unseen by any scatter (artefacts test 7, the fly
#: piercing a liquid tilted 0.5°, 22 % of it not found again: its estimates within 0.03° three
#: scans in a row while truly 0.18° off about z; its bound ±0.15° without this).
HIDDEN_UNDEFINED_DEG = 0.2
#: A cover hid part of the reference's surface where less than this share of it is found
#: again: a sample in the clear, or under a cover that hides none of it, finds 99-100 % (the
#: artefacts set's covered trials that converge: 100 %); the square slab under a coverslip
#: resting on it found 90.4-91 %, just above ``CHANGED_MIN_MATCHED`` (0.9, the bar this once
#: was), and its fit of what is left lay truly 8.6 µm and 0.23° off (full preset), its bound
#: ±8.2 µm and ±0.25° not holding.
HIDDEN_MIN_MATCHED = 0.95
#: What leaves it undefined, in a verdict's words (``settle.end_verdict``'s ``cause``).
HIDDEN_CAUSE = "the surface the cover hides"
#: A failed stall's remedy where its sample reads changed (said after it): the sample's own
#: doubt beside "a larger tolerance, or check the rig" (an outside tester's case: the branch's
#: reference with a fly put back stalled 63 µm and 1.3° off, truly 324 µm and 12.9°, reading
#: 18 % unmatched and 12.5 µm rms deformed, and was told only to start again with a larger
#: tolerance; a fly under 3 µm of table vibration reads changed too, and there the tolerance
#: and the rig are the remedy).
CHANGED_STALL_REMEDY = (
    "the pose estimate is too noisy for this tolerance, the robot does not follow the "
    "commands, or the sample on the platform is not this reference's (it reads changed since "
    "its reference, below, as another sample does): check that it is this reference's, then "
    "start again with a larger tolerance, or check the rig"
)


def hidden_cover(estimate: PoseEstimate) -> bool:
    """Whether a cover ``estimate`` looked beneath (a liquid, a coverslip: seen, or tilted out
    of view) hid part of the reference's surface: found again under ``HIDDEN_MIN_MATCHED``."""
    matched = estimate.quality.matched_reference_fraction
    covered = cover_over(estimate) is not None
    return covered and matched is not None and matched < HIDDEN_MIN_MATCHED


def defined_rotation_deg(estimate: PoseEstimate) -> float:
    """To how many degrees ``estimate``'s rotation defines the sample's: its change reading's
    (``quality.rotation_defined_deg``), or ``HIDDEN_UNDEFINED_DEG`` where a cover looked
    beneath hid part of the reference's surface (``hidden_cover``)."""
    defined = rotation_defined_deg(estimate.quality)
    return max(defined, HIDDEN_UNDEFINED_DEG) if hidden_cover(estimate) else defined


def defined_translation_mm(estimate: PoseEstimate) -> float:
    """To how many mm ``estimate``'s translation defines the sample's: its change reading's
    (``quality.translation_defined_mm``), or where a cover hid part of the reference's surface
    (``hidden_cover``) what the rotation it leaves undefined moves the centroid by, turning
    about an axis as far as the cloud's half-length (√(3 λ1): a uniform extent's), whichever
    is larger (the square slab under a coverslip resting on it, 9-10 % hidden, full preset:
    truly 8.6 µm and 0.23° off, its bound ±8.2 µm and ±0.25° without this)."""
    defined = translation_defined_mm(estimate.quality)
    if not hidden_cover(estimate):
        return defined
    lever_mm = math.sqrt(3.0 * float(np.max(estimate.quality.eigenvalues_mm2)))
    return max(defined, math.radians(HIDDEN_UNDEFINED_DEG) * lever_mm)


def run_bound(
    run: RunState, *, method: Method, defined_deg: float = 0.0, defined_mm: float = 0.0
) -> EndBound | None:
    """The run's final error estimate and 95 % bound from its last scans (``settle``);
    ``defined_deg``, ``defined_mm``: the rotation and translation the last estimate's change
    reading cannot define. Made once for the same scans and estimate (``RunState.bound``):
    the job's verdict and its result ask for the same bound, and ``pca``'s registers its cloud
    on the reference's (10-60 ms)."""
    key = (len(run.records), id(run.estimate), method, defined_deg, defined_mm)
    if run.bound is not None and run.bound[0] == key:
        return run.bound[1]
    bound = _records_bound(run, method=method, defined_deg=defined_deg, defined_mm=defined_mm)
    run.bound = (key, bound, run.estimate)  # the estimate held: its id is not reused meanwhile
    return bound


def _records_bound(
    run: RunState, *, method: Method, defined_deg: float, defined_mm: float
) -> EndBound | None:
    """``run_bound``'s bound, made."""
    free = None if run.estimate is None else run.estimate.free
    return records_bound(
        run.records,
        dt_s=run.limiter.dt_s,
        own_pattern=run.own_pattern.name,
        # a tolerance tighter than the method promises cuts no more of the series: its
        # steps are the noise's, their calibration error far below the floor
        tol=usable_tolerances((run.tracker.tol_t_mm, run.tracker.tol_r_deg), method=method),
        free=free,
        method=method,
        defined_deg=defined_deg,
        defined_mm=defined_mm,
        pitch_um=float(run.own_pattern.voxel_size_um[0]),
        frame_deg2=pca_repeat_deg2(run) if method == "pca" else None,
        rim_mm=pca_rim_mm(run) if method == "pca" else None,
    )


def pca_rim_mm(run: RunState) -> float | None:
    """``pca``'s centroid error from the rim one session sees and the other not, measured on
    the last estimate's cloud against the reference's (``pca_rim``); None without both."""
    if run.reference_model is None or run.estimate is None:
        return None
    return rim_error_mm(run.reference_model, run.estimate)


def pca_repeat_deg2(run: RunState) -> FloatArray | None:
    """``pca``'s frame error that repeats at one pose (``pca_frame``), from the reference's
    cloud (its opened part, whose PCA frame the loop servoes to; the end's cloud is the same
    sample at about the same pose), else the last estimate's eigenvalues and frame (an
    estimator with no reference model)."""
    if run.reference_model is not None:
        return cloud_repeat_deg2(run.reference_model.core_points_mm)
    estimate = run.estimate
    if estimate is None:
        return None
    T = estimate.T_oct_sample if estimate.T_oct_pca is None else estimate.T_oct_pca
    return frame_repeat_deg2(
        estimate.quality.eigenvalues_mm2,
        n_points=estimate.quality.n_points,
        R_oct_frame=T[:3, :3],
    )


def command_end(run: RunState, seen: Seen, command: Command, *, method: Method) -> JobEnds | None:
    """How an accepted estimate's command ends the job, if it does: beyond the robot's reach,
    the convergence verdict (in words, with its remedy and a changed sample's words), or no
    step left on the way (the limits crossed mid-path: the same remedy as out of reach)."""
    if command.out_of_reach is not None:
        return _reach_end(seen, command.out_of_reach)
    if command.status != "running":
        return _verdict_end(run, seen, command, method=method)
    if command.move[2] == 0.0 and not command.hold:
        return _blocked(run, seen, command)
    return None


def _reach_end(seen: Seen, hand: Replacement) -> JobEnds:
    """A put-back beyond the robot's reach: failed, with the hand remedy where the scan's
    reading is one to re-mount the sample by (else why not: a cover's blanking, too little
    seen, a tilt a hand would not make)."""
    if (tilt := cover_tilt(seen.estimate)) is not None:
        return JobEnds(JobState.FAILED, blanked_reach_words(tilt, hand), cover_tilt=tilt)
    if (why := unseen_reach_words(seen.estimate, hand)) is not None:
        return JobEnds(JobState.FAILED, why)
    if (why := flipped_reach_words(hand)) is not None:
        return JobEnds(JobState.FAILED, why)
    if (why := unmatched_tilt_words(seen.estimate, hand)) is not None:
        return JobEnds(JobState.FAILED, why)
    return JobEnds(JobState.FAILED, hand.reason(), replacement=hand)


def _verdict_end(run: RunState, seen: Seen, command: Command, *, method: Method) -> JobEnds | None:
    """The convergence verdict of a command no longer running, in words with its remedy and a
    changed sample's words; None: another scan first (an unvouched bound, a pooled mean
    without the last scan's evidence)."""
    why = series = run.tracker.why if run.plan is None else run.plan.why
    defined_deg = defined_rotation_deg(seen.estimate)
    defined_mm = defined_translation_mm(seen.estimate)
    bound = run_bound(run, method=method, defined_deg=defined_deg, defined_mm=defined_mm)
    tol = (run.tracker.tol_t_mm, run.tracker.tol_r_deg)
    defined = defined_deg <= tol[1] and defined_mm <= tol[0]
    dim = dim_scans(run, last=DIM_SCANS)  # the bound's: the series is dim
    changed_since = seen.estimate.quality.changed
    unvouched = command.status == "converged" and not vouches(bound, tol=tol, changed=changed_since)
    if unvouched and defined and run.extra_scans < EXTRA_SCANS:
        run.extra_scans += 1  # another scan narrows the bound (the steps since are in it)
        return None
    pooled = None
    if command.status == "stalled" and run.plan is not None and defined:
        pooled = pooled_words(bound, tol=tol, method=method, why=why, changed=changed_since)
        pooled = None if dim is not None else pooled  # its mean shares the dim bias
        if pooled is not None and not _evidence(run, seen):
            if run.extra_scans < EXTRA_SCANS:  # one full scan at rest, then judged again
                run.extra_scans += 1
                run.plan.take_full()
                return None
            pooled = None
    cut = None if pooled is not None else _stall_cut(run, seen, command, bound=bound, tol=tol)
    if cut is not None:  # the robot's limits stopped it, not the estimate's floor
        return JobEnds(JobState.FAILED, _with_changed(cut[0], seen, dim), replacement=cut[1])
    if pooled is not None:  # the still scans' mean earns what none alone did
        free = seen.estimate.free  # named with their bound, as a series' converged does
        tail = "" if free is None else f" on the DoF the shape tells; {free.words()}"
        verdict = Ended(JobState.CONVERGED, pooled + tail)
    else:
        verdict = end_verdict(
            command.status,
            why,
            bound=bound,
            tol=tol,
            method=method,
            defined_deg=defined_deg,
            defined_mm=defined_mm,
            changed=changed_since,
            cause=HIDDEN_CAUSE if _hidden_by_cover(seen.estimate) else None,
        )
    # A series' verdict rests on its last scans.
    dim = dim if verdict.state != JobState.CONVERGED else dim_scans(run, last=VERDICT_SCANS)
    ended, why = dim_end(dim, verdict.state, verdict.why, series=series)
    failed = ended == JobState.FAILED
    return JobEnds(
        ended,
        _with_changed(why, seen, dim, failed=failed),
        unbounded=failed and verdict.unbounded,
    )


def _hidden_by_cover(estimate: PoseEstimate) -> bool:
    """Whether what leaves the pose undefined is the surface a cover hides: its words say so
    (``hidden_words``), or it hid part with nothing else read changed."""
    hidden = hidden_cover(estimate) and not estimate.quality.changed
    return hidden or hidden_words(estimate) is not None


def _with_changed(why: str, seen: Seen, dim: Dimness | None, *, failed: bool = False) -> str:
    """``why`` with what a verdict says of the sample's change (``change_said``); a failed
    stall's remedy on a sample that reads changed doubts the sample too
    (``CHANGED_STALL_REMEDY``)."""
    changed = change_said(seen.estimate, dim=dim)
    if changed is None:
        return why
    if failed and changed == change_words(seen.estimate.quality):  # not a cover's hiding
        why = why.replace(remedy("stalled", method=seen.estimate.method), CHANGED_STALL_REMEDY)
    return f"{why}; {changed}"


def change_said(estimate: PoseEstimate, *, dim: Dimness | None) -> str | None:
    """What a verdict says of the sample's change beside it: a changed sample's words
    (``change_words``), none where its unmatched share alone reads changed and a dim session
    (``dim``, said) or a cover seen over it (``covered.hidden_words``) explains that share."""
    if unmatched_only(estimate.quality):
        if dim is not None:
            return None  # the unmatched share is the dim session's (``dim``), said
        if (hidden := hidden_words(estimate)) is not None:
            return hidden
    return change_words(estimate.quality)


def dim_scans(run: RunState, *, last: int) -> Dimness | None:
    """The ``last`` used scans on the reference's grid where they are far dimmer than the
    reference's (``dim``), naming the cover the last scan saw over the sample (what dims
    them then); None: they are not, or nothing tells."""
    dim = dimness(
        run.records,
        reference_points=run.reference_points,
        own_pattern=run.own_pattern.name,
        last=last,
    )
    if dim is None or not dim.dim:
        return None
    cover = cover_over(run.estimate)
    return dim if cover is None else dataclasses.replace(dim, cover=cover_name(cover))


def _blocked(run: RunState, seen: Seen, command: Command) -> JobEnds:
    """No step left on the way (the limits crossed mid-path): failed, with the remedy that
    re-places the sample nearer the centre of the robot's range (``limit_cut.centring``:
    turned by what is left of its correction alone, the robot would stand at the same
    limit), or, the hexapod's pose unread, by what is left."""
    T_oct_sample, v_o, omega_o = seen.estimate.T_oct_sample, command.v_o, command.omega_o
    limiter = run.limiter
    why = limiter.blocked_words(T_oct_sample, v_o, omega_o, remedy=False)
    try:
        hand = centring(
            limiter,
            T_oct_sample=T_oct_sample,
            error=command.error,
            why=why,
            free=seen.estimate.free,
        )
    except DeviceError:
        words = limiter.blocked_words(T_oct_sample, v_o, omega_o)
        return JobEnds(
            JobState.FAILED, words, replacement=Replacement.from_error(command.error, why=why)
        )
    words = (
        f"the next step would leave {why}; re-mount the sample by hand nearer the centre of "
        f"the robot's range ({hand.words()}), then start again"
    )
    return JobEnds(JobState.FAILED, words, replacement=hand)


def _stall_cut(
    run: RunState,
    seen: Seen,
    command: Command,
    *,
    bound: EndBound | None,
    tol: tuple[float, float],
) -> tuple[str, Replacement] | None:
    """A stall whose steps the robot's limits cut, with the sample beyond the tolerance
    (``limit_cut``): its reason and the remedy that re-places the sample nearer the centre
    of the robot's range; None: the stall is the estimate's (``settle``)."""
    if command.status != "stalled":
        return None
    return cut_end(
        run.records,
        run.limiter,
        T_oct_sample=seen.estimate.T_oct_sample,
        v_o=command.v_o,
        omega_o=command.omega_o,
        error=command.error,
        last_made=False,  # the verdict's own step is not made
        why=run.tracker.why if run.plan is None else run.plan.why,
        bound=bound,
        tol=tol,
        free=seen.estimate.free,
    )


def iterations_end(run: RunState, *, method: Method, max_iterations: int) -> JobEnds:
    """A run that reached ``max_iterations`` without a verdict: failed, in the words of a
    stall the robot's limits cut where they did (``limit_cut``: the paper strategy judges no
    window of shortened steps, so such a run ends here), with the remedy that re-places the
    sample nearer the centre of the robot's range."""
    why = f"not converged after {max_iterations} iterations"
    used = [r for r in run.records if not (r.rejected or r.failed_scan or r.bringing_in)]
    if not used:
        return JobEnds(JobState.FAILED, why)
    last = used[-1]
    twist = np.asarray(last.sample_twist, dtype=np.float64)  # (mm/s, deg/s)
    cut = cut_end(
        run.records,
        run.limiter,
        T_oct_sample=last.T_oct_sample,
        v_o=twist[:3],
        omega_o=np.deg2rad(twist[3:]),
        error=last.error,
        last_made=True,
        why=why,
        bound=run_bound(run, method=method),
        tol=(run.tracker.tol_t_mm, run.tracker.tol_r_deg),
        free=None if run.estimate is None else run.estimate.free,
    )
    if cut is None:
        return JobEnds(JobState.FAILED, why)
    return JobEnds(JobState.FAILED, cut[0], replacement=cut[1])


def _evidence(run: RunState, seen: Seen) -> bool:
    """Whether the last scan may end a verdict, as a fast series' last one must: a full scan
    of the reference's pattern, or a window that carries its evidence (``whole_view``: the
    whole sample inside, the last full-field look showing nothing beyond it)."""
    plan, pattern = run.plan, seen.pattern or run.own_pattern
    if plan is None or not plan.is_window(pattern):
        return pattern == run.own_pattern
    return plan.params.window_verdict and run.window_words is None


def with_artefacts(state: JobState, reason: str, estimate: PoseEstimate | None) -> str:
    """A failed job's reason with what its last scan showed besides the sample (issue 21,
    point 4: the artefact named, with its remedy), unless the reason says it already."""
    report = None if estimate is None else estimate.artefacts
    words = None if report is None else report.words()
    if state != JobState.FAILED or words is None or words in reason:
        return reason
    return f"{reason}; the last scan showed {words}"
