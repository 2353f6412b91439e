"""The servo loop's ``judge`` step: whether a scan is used, and how (the points it kept, the
window's cut, the verify checks, the field of view's border, then the estimate gate)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from server.devices.presets import ScanPreset
from server.estimation.artefacts import Interface
from server.estimation.estimator import PoseEstimate
from server.estimation.platform_shift import UNSEEN_LAYER_UM
from server.estimation.verify import border_words, scan_problem
from server.geometry.transforms import FloatArray
from server.servo.cover_tilt import buried_words, cover_tilt, lost_glass_disagrees
from server.servo.params import JobState, ServoParams
from server.servo.safety import GateVerdict
from server.servo.steps import JobEnds, Judged, RunState, Seen
from server.servo.strategy import ascans

__all__ = [
    "BRING_IN",
    "LOST_COVER",
    "RETAKE",
    "cover_problem",
    "failed_scan",
    "judge",
    "layer_unread",
    "points_needed",
    "unread_layer",
    "unseen_layer",
]

#: The verdict of an estimate taken to bring the sample into view: not judged by the gate.
BRING_IN = GateVerdict(
    accepted=True, innovation_mm=0.0, innovation_deg=0.0, bound_mm=math.inf, bound_deg=math.inf
)
#: A window's cloud cut off by the window's border: not used, taken again on the full pattern.
RETAKE = dataclasses.replace(BRING_IN, accepted=False)


def judge(run: RunState, seen: Seen, *, params: ServoParams, T_reference: FloatArray) -> Judged:
    """judge: whether the scan is used. Too few points end the job (the sample lost); a
    window that cut the sample off, or a scan that matched nothing or too little near the
    goal, is taken again; a cloud at the border is brought in from afar (the fast plan;
    without it the job fails: raises JobEnds); any other goes to the gate."""
    plan, estimate = run.plan, seen.estimate
    q = estimate.quality
    window = plan is not None and plan.is_window(seen.pattern)
    need = points_needed(run, seen.pattern, floor=params.min_points, window=window)
    # Like with like: the reference's n_points counts its kept cloud (with the detail
    # for ICP), so the current scan's kept cloud is what is compared, not its PCA share.
    n_kept = len(estimate.points_mm)
    # A window that cut the sample off or missed it: its fault, not the sample's (the
    # full pattern, next, tells).
    cut_off = window and (q.touches_fov_border or n_kept < need)
    if n_kept < need and not cut_off:
        # A cover over the sample that blanks it: the person tilts it (``cover_tilt``).
        tilt = cover_tilt(estimate)
        # A cover that buries the sample without clipping: in view, the cover's words.
        buried = None if tilt is not None else buried_words(estimate)
        why = (
            tilt.reason()
            if tilt is not None
            else buried
            if buried is not None
            else "the sample is not in view, or too little of it shows: put it back under the "
            "scanner near its reference pose, check that the scan shows it as clearly as the "
            "reference's (a scan far dimmer than it, its focus or light source off, keeps "
            "too few points) and start again"
        )
        raise JobEnds(
            JobState.FAILED, f"too few points: {n_kept} < {need} ({why})", cover_tilt=tilt
        )
    bringing_in = retake = False
    failed = (
        None
        if cut_off
        else failed_scan(run, estimate, seen.pattern, params=params, T_reference=T_reference)
    )
    if cut_off and plan is not None:  # (a window is always the plan's)
        retake = True  # the window cut the sample off: the full pattern next, no step
        plan.window_cut()
    elif failed is not None:
        retake = True  # matched nothing, or too little near the goal: taken again
        if window and plan is not None and layer_unread(run, estimate):
            plan.window_cut(for_good=True)  # the full pattern reads the platform
    elif q.touches_fov_border:
        if plan is None:
            grid = seen.pattern or run.own_pattern
            raise JobEnds(
                JobState.FAILED, border_words(estimate.points_mm, grid, estimate.artefacts)
            )
        # Far from the reference, a cut-off cloud is brought into view; near it, the
        # view is the reference's own (whose cloud may touch the border too).
        offset_mm = estimate.T_oct_sample[:3, 3] - T_reference[:3, 3]
        bringing_in = float(np.linalg.norm(offset_mm)) > plan.params.bring_in_beyond_mm
    t_ctl = time.perf_counter()  # the control's time begins with the verdict
    verdict = (
        RETAKE
        if retake
        else BRING_IN
        if bringing_in
        else run.gate.judge(estimate.T_oct_sample, cov=q.pose_cov)
    )
    return Judged(
        verdict=verdict, failed=failed, bringing_in=bringing_in, n_kept=n_kept, control_t0_s=t_ctl
    )


def points_needed(run: RunState, pattern: ScanPreset | None, *, floor: int, window: bool) -> int:
    """Fewest points a scan on ``pattern`` must keep: the reference's share, on a grid with
    fewer A-scans as many fewer, never under ``floor`` (a window is a piece of the
    reference's grid)."""
    if pattern is None or pattern == run.own_pattern or window:
        return run.min_points
    share = ascans(pattern) / ascans(run.own_pattern)
    return max(floor, int(run.min_points * share))


#: What ``cover_problem``'s words say of a cover seen earlier and lost (the loop's remedy).
LOST_COVER = "seen earlier in this run"


def cover_problem(run: RunState, estimate: PoseEstimate, *, on_reference_grid: bool) -> str | None:
    """Why a scan on the reference's grid that does not see the cover this run saw over the
    sample cannot be used (None: it can). Its refraction is then uncorrected: a coverslip
    shifts what lies beneath it by (n - 1)·t = 78 µm along the beam, a liquid by a third of
    its depth, and the estimate reads within tolerance while that far off (the soak's ant
    under a coverslip tilted 1.8°: seen on its first scans, not once the hexapod had turned
    it further, 'converged' 78 µm off), unless the estimator took an unseen glass's delay
    off, measured by the platform beneath it (``estimation.unseen_layer``), and a coverslip
    seen earlier would delay it as much (``cover_tilt.lost_glass_disagrees``). Remembers the
    cover where it is seen, and the sample's rotation then (``cover_tilt.tilt_for_reference``)."""
    report = estimate.artefacts
    found = report.interfaces if report is not None else ()
    over = _covers_over(estimate)
    run.floor = run.floor or next((i for i in found if i.kind == "dish"), None)
    if over:
        if run.cover is None:
            run.cover = over[0]
            run.cover_R_oct_sample = np.asarray(estimate.T_oct_sample, dtype=np.float64)[:3, :3]
        return None
    layer_um = estimate.quality.unseen_layer_um  # an unseen glass's delay taken off already
    run.layer_um = run.layer_um if layer_um is None else layer_um
    if not on_reference_grid or not estimate.quality.matched:
        return None
    if run.cover is None:
        if layer_unread(run, estimate):
            return unread_layer(run.layer_um)
        if run.floor is not None or layer_um is not None:
            return None
        return unseen_layer(estimate.quality.platform_shift_um)
    c = run.cover
    if layer_um is not None:
        return lost_glass_disagrees(c, layer_um, estimate=estimate, R_seen=run.cover_R_oct_sample)
    return (
        f"a {c.kind} over the sample, {LOST_COVER} at {c.depth_mm:.2f} mm depth, is "
        "not seen in this scan: the depths beneath it would go uncorrected for its refraction "
        "and the estimate would be off along the beam by as much. Remedy: remove it for the "
        "best accuracy, or keep the same cover for the reference and every follow-up, set so "
        "that its faces show in every scan (a face within ~2° of facing the beam blanks the "
        "A-scans beneath it; one tilted further may not show at all)"
    )


def layer_unread(run: RunState, estimate: PoseEstimate) -> bool:
    """Whether ``estimate`` reads no platform to take off the unseen glass's delay this run's
    scans that read it took off (``RunState.layer_um``; none over it seen): a window beside
    too little plate (soak seed 5, test 14: the branch under a coverslip the operator tilted to
    8°, its faces past the scanner; the full and coarse scans took 78 µm off, the windows
    nothing, and the job servoed to the windows, failed 39-77 µm off, its words blaming the
    estimate's noise)."""
    q = estimate.quality
    if run.layer_um is None or q.unseen_layer_um is not None or q.platform_shift_um is not None:
        return False
    return not _covers_over(estimate)  # a cover seen is corrected for itself


def _covers_over(estimate: PoseEstimate) -> list[Interface]:
    """The covers over the sample (a coverslip, a liquid) the scan saw and looked beneath."""
    report = estimate.artefacts
    found = report.interfaces if report is not None else ()
    return [i for i in found if i.corrected and i.kind in ("coverslip", "liquid")]


def unread_layer(layer_um: float | None) -> str:
    """Why a scan that reads no platform cannot be used where this run's scans took an unseen
    glass's ``layer_um`` off (``layer_unread``), in words with the remedy."""
    return (
        f"an unseen glass over the sample (a coverslip whose faces reflect past the scanner) "
        f"delays it by {layer_um or 0.0:.0f} µm, taken off the scans that read the platform "
        "beneath it, and this scan reads no platform to take it off: its estimate would be off "
        "along the beam by as much. Remedy: tilt the coverslip so that its faces show in every "
        "scan (2-3° off the beam at the reference pose), or take it away"
    )


def unseen_layer(shift_um: float | None) -> str | None:
    """Why a scan whose platform lies ``shift_um`` deeper than at the reference (both against
    the robot's prediction) cannot be used, where no cover shows and no glass's delay was
    taken off (None: it can): an unseen optical layer delays the sample by as much
    (``estimation.platform_shift``; a coverslip seen earlier is taken off:
    ``estimation.unseen_layer``)."""
    if shift_um is None or shift_um <= UNSEEN_LAYER_UM:
        return None
    return (
        f"the platform lies {shift_um:.0f} µm deeper than at the reference, against where the "
        "robot's pose puts it, and no cover's face shows: an optical layer the reference did "
        "not have lies over the sample (a coverslip or a lid tilted beyond ~3°, whose faces "
        "reflect past the scanner, not seen earlier to know its thickness; a liquid, which "
        "delays the sample less than the platform beneath it; a window), and it delays the "
        "sample beneath it (a 0.15 mm coverslip: 78 µm), so the estimate would be off along "
        "the beam. Remedy: take the cover away, or keep the same cover for the reference and "
        "every follow-up, tilted by 2-3° so that its faces show (level, it blanks the A-scans "
        "beneath it); if there is none, check the scanner's reference arm and the hand-eye "
        "calibration"
    )


def failed_scan(
    run: RunState,
    estimate: PoseEstimate,
    pattern: ScanPreset | None,
    *,
    params: ServoParams,
    T_reference: FloatArray,
) -> str | None:
    """Why this scan cannot be used, in words (None: it can; ``verify.scan_problem``)."""
    plan = run.plan
    grid = pattern or run.own_pattern
    on_grid = grid == run.own_pattern or (plan is not None and plan.is_window(pattern))
    lost_cover = cover_problem(run, estimate, on_reference_grid=on_grid)
    if lost_cover is not None:
        return lost_cover
    return scan_problem(
        estimate.quality,
        estimate.points_mm,
        T_oct_sample=estimate.T_oct_sample,
        T_reference=T_reference,
        tolerances=params.tolerances(),
        grid=grid,
        on_reference_grid=on_grid,
        used_at_border_within_mm=None if plan is None else plan.params.bring_in_beyond_mm,
        params=params.verify,
        artefacts=estimate.artefacts,
    )
