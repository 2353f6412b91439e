"""`octservo demo`: the paper's trials (TABLE II) in simulation, headless.

For each trial: take the reference C-scan with the sample's frame at the trial's
``reference_pose``; put the sample back (a new placement) with its frame at ``initial_pose``
(changed, when the trial says how: ``repositioned_sample`` and/or a ``change`` list); run the
loop with the trial's gains; report the final feature error (what the paper reports, measured
by the OCT itself) and the final TRUE error from the simulator's ground truth (for a changed
sample, of the rigid motion of its material, never of its own PCA frame).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.operator import Operator
from server.bench.rig_breakdown import breakdown_json
from server.bench.site_result import site_fields
from server.bench.trial_result import FALSE_SUCCESS_FACTOR, TrialResult, summarize
from server.bench.trial_rig import TrialRig, trial_rig
from server.bench.trial_table import change_label, format_table
from server.bench.trials import Six, Trial, TrialsFile, load_trials
from server.devices.clock import RigTimeLedger
from server.devices.sim.change_specs import changes_json
from server.devices.sim.realism import Realism
from server.devices.sim.rig import CalibrationError
from server.estimation.estimator import PoseEstimate
from server.geometry.transforms import invert_T, pose_error
from server.servo.loop import Method, ServoParams, ServoResult
from server.servo.session import ReferenceUnusable
from server.servo.strategy import Strategy

__all__ = [  # the trials and their results are this command's interface too
    "FALSE_SUCCESS_FACTOR",
    "Six",
    "Trial",
    "TrialResult",
    "TrialRig",
    "TrialsFile",
    "change_label",
    "format_table",
    "load_trials",
    "run_demo",
    "run_trial",
    "summarize",
    "trial_rig",
    "write_json",
]


def run_trial(
    trial: Trial,
    *,
    method: Method = "pca+icp",
    preset: str = "half",
    calibration_error: CalibrationError = CalibrationError(1.0, 0.2, seed=7),
    seed: int = 0,
    base_dir: Path | None = None,
    max_iterations: int = 100,
    tol_t_mm: float | None = None,
    tol_r_deg: float | None = None,
    realism: Realism = "ideal",
    strategy: Strategy = "paper",
    operator: Operator = Operator(),
    site_weighting: bool = True,
) -> TrialResult:
    """One trial in a fresh simulated rig (tolerances None: the method's defaults) at the
    scanner realism ``realism``, with the servo ``strategy``; where a run ends with the
    sample beyond the robot's reach, the ``operator`` puts it back as its remedy says."""
    servo = ServoParams(
        method=method,
        lambda_t=trial.lambda_t,
        lambda_r=trial.lambda_r,
        max_iterations=max_iterations,
        tol_t_mm=trial.tol_t_mm if tol_t_mm is None else tol_t_mm,
        tol_r_deg=trial.tol_r_deg if tol_r_deg is None else tol_r_deg,
        acquire_followup=False,
        strategy=strategy,
    )
    try:
        setup = trial_rig(
            trial,
            method=method,
            preset=preset,
            calibration_error=calibration_error,
            seed=seed,
            base_dir=base_dir,
            realism=realism,
            site_weighting=site_weighting,
        )
    except ReferenceUnusable as exc:  # this trial fails in words; the run goes on
        return _unusable_reference(trial, str(exc), servo=servo, realism=realism)
    rig_t0_s, ledger_t0 = setup.rig.clock.now_s(), setup.rig.clock.ledger()
    first = result = setup.loop(servo).run()
    rng = np.random.default_rng(seed + 1000 * trial.test + 7)
    hands = 0
    tilts: list[dict[str, Any]] = []
    while True:  # the person follows the end's remedy, then the robot goes on
        tilt = None
        if (
            result.replacement is not None
            and result.replacement.kind == "replace_sample"
            and hands < operator.max_replacements
        ):
            operator.replace(setup.rig, result.replacement, rng=rng)
            hands += 1
        elif result.cover_tilt is not None and len(tilts) < operator.max_cover_tilts:
            tilt = operator.tilt_cover(setup.rig, result.cover_tilt, rng=rng)
            if tilt is None:
                break
            tilts.append(tilt)
        else:
            break
        result = setup.loop(servo).run()
        first = first if first.records else result  # a blanked first run saw no pose
        if tilt is not None:
            tilt["then"] = result.state
    return _trial_result(
        trial,
        setup,
        result,
        servo=servo,
        realism=realism,
        first=first,
        hand_replacements=hands,
        cover_tilts=tilts or None,
        rig_time_s=setup.rig.clock.now_s() - rig_t0_s,
        spent=setup.rig.clock.ledger().since(ledger_t0),
    )


def _unusable_reference(
    trial: Trial, why: str, *, servo: ServoParams, realism: Realism
) -> TrialResult:
    """A trial whose reference scan cannot be servoed to: failed before any motion."""
    nan6 = [math.nan] * 6
    return TrialResult(
        test=trial.test,
        sample=trial.sample,
        method=servo.method,
        converged=False,
        state="failed",
        reason=why,
        iterations=0,
        initial_error=nan6,
        final_feature_error=nan6,
        final_true_error=nan6,
        paper_initial_error=list(trial.initial_error) if trial.initial_error else None,
        wall_s=0.0,
        tolerances=servo.tolerances(),
        rig_time_s=0.0,
        realism=realism,
        strategy=servo.strategy,
        artefacts=None if trial.artefacts is None else trial.artefacts.as_given(),
    )


def _trial_result(
    trial: Trial,
    setup: TrialRig,
    result: ServoResult,
    *,
    servo: ServoParams,
    realism: Realism,
    first: ServoResult | None = None,
    hand_replacements: int = 0,
    cover_tilts: list[dict[str, Any]] | None = None,
    rig_time_s: float | None = None,
    spent: RigTimeLedger | None = None,
) -> TrialResult:
    """What the loop came to against the truth of the rig it ran on (``first``: the trial's
    first run, where a person put the sample back since; ``rig_time_s``: all of it,
    ``spent``: where it went)."""
    first = result if first is None else first
    rig = setup.rig
    ref_name, rep_name = trial.samples()
    change = rig.sample.change
    nan6 = [math.nan] * 6
    return TrialResult(
        test=trial.test,
        sample=trial.sample,
        method=servo.method,
        converged=result.state == "converged",
        state=result.state,
        reason=result.reason,
        iterations=result.iterations,
        initial_error=first.records[0].error.tolist() if first.records else nan6,
        final_feature_error=(
            result.final_error.tolist() if result.final_error is not None else nan6
        ),
        final_true_error=pose_error(setup.T_ref_true, rig.true_T_oct_sample()).tolist(),
        paper_initial_error=list(trial.initial_error) if trial.initial_error else None,
        wall_s=result.wall_s,
        tolerances=servo.tolerances(),
        rig_time_s=result.rig_time_s if rig_time_s is None else rig_time_s,
        hand_replacements=hand_replacements,
        cover_tilts=cover_tilts,
        repositioned_sample=rep_name if rep_name != ref_name else None,
        change=changes_json(trial.change) if trial.change else None,
        artefacts=None if trial.artefacts is None else trial.artefacts.as_given(),
        true_scale_change_pct=None if change is None else change.scale_change_pct,
        visible_fit_error=None if change is None else list(change.visible_fit_error),
        true_scale_change_axes_pct=(
            None
            if change is None or change.scale_change_axes_pct is None
            else list(change.scale_change_axes_pct)
        ),
        **_estimate_change(result.final_estimate),
        realism=realism,
        strategy=servo.strategy,
        patterns=_pattern_counts(result.records),
        **({} if spent is None else breakdown_json(spent)),
        **_undetermined(setup, result.final_estimate),
        **_bound(result),
        **site_fields(setup.site, setup.site_region, rig, result.final_estimate),
    )


def _bound(result: ServoResult) -> dict[str, Any]:
    """The job's final error estimate and 95 % bound (nothing without one)."""
    b = result.bound
    if b is None:
        return {}
    return {
        "final_estimate_t_um": 1000.0 * b.t_mm,
        "final_estimate_r_deg": b.r_deg,
        "bound95_t_um": 1000.0 * b.bound_t_mm,
        "bound95_r_deg": b.bound_r_deg,
    }


def _undetermined(setup: TrialRig, estimate: PoseEstimate | None) -> dict[str, Any]:
    """Where the reference leaves DoF undetermined: the true error without them and, per DoF,
    the last estimate's bound against the truth's part along it (nothing without such DoF)."""
    free = None if estimate is None else estimate.free
    if free is None:
        return {}
    T_ref = setup.reference.T_oct_sample
    # The truth in the reference's measured convention (its PCA frame, not the mesh's).
    X = invert_T(setup.T_ref_true) @ T_ref
    true_error = pose_error(T_ref, setup.rig.true_T_oct_sample() @ X)
    determined, parts = free.observability.split(true_error)
    # An untold slide quotes no bound (``UNTOLD_SLIDE_MM``: "not measured"): None, and no
    # figure is false.
    rows = [
        {
            "dof": dof.words(),
            "bound": float(b) if np.isfinite(b) else None,
            "true": float(t),
            "holds": bool(abs(t) <= b),
        }
        for dof, b, t in zip(free.observability.free, free.bounds(), parts, strict=True)
    ]
    return {"true_determined_error": determined.tolist(), "undetermined": rows}


def _pattern_counts(records: Sequence[Any]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in records:
        name = r.pattern or "configured"
        counts[name] = counts.get(name, 0) + 1
    return counts


def _estimate_change(estimate: PoseEstimate | None) -> dict[str, Any]:
    """What the last estimate said of the sample's change (nothing without one)."""
    if estimate is None:
        return {}
    q = estimate.quality
    return {
        "estimated_scale_change_pct": q.scale_change_pct,
        "estimated_scale_change_axes_pct": (
            None if q.scale_change_axes_pct is None else list(q.scale_change_axes_pct)
        ),
        "estimated_scale_held": q.scale_held,
        "estimated_surface_offset_um": q.surface_offset_um,
        "estimated_deformation_um": q.deformation_um,
        "matched_reference_fraction": q.matched_reference_fraction,
        "flagged_changed": q.changed,
    }


def run_demo(
    *,
    trials: Sequence[Trial],
    methods: Sequence[Method],
    preset: str,
    calibration_error: CalibrationError,
    base_dir: Path | None = None,
    progress: Callable[[TrialResult], None] | None = None,
    tol_t_mm: float | None = None,
    tol_r_deg: float | None = None,
    realism: Realism = "ideal",
    strategy: Strategy = "paper",
    site_weighting: bool = True,
) -> dict[str, Any]:
    """Runs every trial with every method; returns the JSON document of ``--json``."""
    out: dict[str, Any] = {
        "preset": preset,
        "realism": realism,
        "strategy": strategy,
        "methods": {},
    }
    for method in methods:
        results = []
        for trial in trials:
            r = run_trial(
                trial,
                method=method,
                preset=preset,
                calibration_error=calibration_error,
                base_dir=base_dir,
                tol_t_mm=tol_t_mm,
                tol_r_deg=tol_r_deg,
                realism=realism,
                strategy=strategy,
                site_weighting=site_weighting,
            )
            results.append(r)
            if progress is not None:
                progress(r)
        out["methods"][method] = {
            "trials": [r.to_json() for r in results],
            "summary": summarize(results),
            "table": format_table(results, summarize(results)),
        }
    if len(methods) == 1:  # the flat form for a single method
        only = out["methods"][methods[0]]
        out["trials"], out["summary"] = only["trials"], only["summary"]
    return out


def write_json(path: str | Path, document: dict[str, Any]) -> None:
    """Atomic write: a reader never sees half a file."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    doc = {k: v for k, v in document.items()}
    for m in doc.get("methods", {}).values():
        m.pop("table", None)
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=True))
    tmp.replace(p)
