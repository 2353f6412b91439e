"""`octservo demo`: the paper's trials (TABLE II) in simulation, headless.

For each trial: take the reference C-scan with the sample's frame at the trial's
``reference_pose``; put the sample back (a new placement) with its frame at ``initial_pose``
(changed, when the trial says how: ``repositioned_sample`` and/or a ``change`` list); run the
loop with the trial's gains; report the final feature error (what the paper reports, measured
by the OCT itself) and the final TRUE error from the simulator's ground truth (for a changed
sample, of the rigid motion of its material, never of its own PCA frame).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from server.data import TRIAL_SETS, trials_text
from server.devices.interfaces import OctScanner
from server.devices.sim.change_specs import Change, changes_json
from server.devices.sim.realism import Realism, SessionLevels
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.devices.sim.samples import SampleModel, load_sample_mesh, procedural_sample
from server.estimation.estimator import PoseEstimate
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import pose_error
from server.servo.loop import Method, ServoLoop, ServoParams
from server.servo.observe import acquire
from server.servo.session import build_reference
from server.servo.strategy import Strategy

Six = tuple[float, float, float, float, float, float]


class Trial(BaseModel):
    """One row of a trials file (table2.json's schema)."""

    model_config = ConfigDict(extra="ignore")

    test: int
    sample: str = Field(description="a procedural sample name or a mesh file (mm)")
    repositioned_sample: str | None = Field(
        default=None,
        description="the sample put back, when it changed since the reference: a procedural "
        "name or a mesh file in the REFERENCE mesh's coordinates (a material point keeps its "
        "coordinates)",
    )
    change: list[Change] | None = Field(
        default=None,
        description='how the sample put back changed, applied in order, e.g. [{"cut": '
        '{"fraction": 0.2, "side": "+x"}}, {"shrink": {"pct": 3}}] (server/devices/sim/changes.py)',
    )
    lambda_t: float = Field(gt=0)
    lambda_r: float = Field(gt=0)
    initial_pose: Six
    reference_pose: Six | None = None
    initial_error: Six | None = None
    final_error: Six | None = None
    tol_t_mm: float | None = Field(
        default=None,
        gt=0,
        description="this trial's |t| tolerance (mm; default: the method's; --tol-t-mm wins)",
    )
    tol_r_deg: float | None = Field(
        default=None,
        gt=0,
        description="this trial's |θu| tolerance (deg; default: the method's; --tol-r-deg wins)",
    )

    @field_validator("change", mode="before")
    @classmethod
    def _one_or_many(cls, v: Any) -> Any:
        return [v] if isinstance(v, dict) else v

    @field_validator("initial_pose", "reference_pose", "initial_error", "final_error")
    @classmethod
    def _finite(cls, v: Six | None) -> Six | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("poses must be finite numbers")
        return v

    def reference(self) -> Six:
        """Where the reference was taken: given, or initial_pose + initial_error (as printed)."""
        if self.reference_pose is not None:
            return self.reference_pose
        if self.initial_error is None:
            raise ValueError(f"trial {self.test}: give reference_pose or initial_error")
        return tuple(a + b for a, b in zip(self.initial_pose, self.initial_error, strict=True))  # type: ignore[return-value]

    def samples(self) -> tuple[str, str]:
        """(reference sample, repositioned sample). The paper's test 10 ("degraded fly")
        compares an intact fly's reference with the degraded fly put back."""
        if self.repositioned_sample is not None:
            return self.sample, self.repositioned_sample
        if self.sample.replace(" ", "-") == "degraded-fly":
            return "fly", "degraded-fly"
        return self.sample, self.sample


class TrialsFile(BaseModel):
    model_config = ConfigDict(extra="ignore")
    trials: list[Trial]


def load_trials(path: str | Path | None = None, *, builtin: str = "paper") -> list[Trial]:
    """Trials from a file of table2.json's schema; when path is None, a built-in set: the
    paper's own (``paper``) or the changed samples (``changed``)."""
    if path is None:
        text = trials_text(builtin)
        source = TRIAL_SETS[builtin]
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ValueError(f"cannot read trials file {p}: {exc.strerror}") from None
        source = str(p)
    try:
        return TrialsFile.model_validate_json(text).trials
    except ValidationError as exc:
        raise ValueError(f"{source} is not a valid trials file:\n{exc}") from None


def _sample(
    name: str, base_dir: Path | None, *, reference: SampleModel | None = None
) -> SampleModel:
    """A procedural sample or a mesh file; with ``reference``, the sample put back: a mesh
    file is then in the reference's coordinates and keeps the reference's true frame."""
    key = name.replace(" ", "-")
    if Path(name).suffix.lower() in {".stl", ".ply", ".obj"}:
        path = Path(name) if base_dir is None or Path(name).is_absolute() else base_dir / name
        return load_sample_mesh(path, name=path.stem, reference=reference)
    return procedural_sample(key)


#: A ``converged`` whose true error exceeds this many tolerances counts as a failure.
FALSE_SUCCESS_FACTOR = 3.0


@dataclasses.dataclass(frozen=True)
class TrialResult:
    test: int
    sample: str
    method: str
    converged: bool
    state: str
    reason: str
    iterations: int
    initial_error: list[float]
    """Feature error at the first iteration (paper's sign: reference − current; mm, deg)."""
    final_feature_error: list[float]
    """Last feature error, as the OCT measures it (what the paper reports)."""
    final_true_error: list[float]
    """Ground truth: reference pose − reached pose of the sample's true frame."""
    paper_initial_error: list[float] | None
    wall_s: float
    """Compute wall seconds of the loop (here, rendering the volumes included)."""
    tolerances: tuple[float, float] = (math.nan, math.nan)
    """(tol_t_mm, tol_r_deg) the run was judged with."""
    rig_time_s: float = math.nan
    """Rig seconds of the loop, on the simulated rig's clock: acquisitions, compute, moves
    and settling (the reference scan before it not included)."""
    repositioned_sample: str | None = None
    """The sample put back, when it is not the reference's."""
    change: list[dict[str, Any]] | None = None
    """The trial's change spec, as given."""
    true_scale_change_pct: float | None = None
    """For a change that moved material (shrink, scale, deform): the true size change of the
    material's RMS radius, % (negative: shrunk); per sample axis in the next field."""
    true_scale_change_axes_pct: list[float] | None = None
    visible_fit_error: list[float] | None = None
    """For a changed sample: [µm, deg] between the best rigid fit of the material the OCT
    sees from above and the truth (the fit of all of it): where material moved unevenly (a
    deformation), no estimate from the top view is defined better (``SampleChange``)."""
    estimated_scale_change_pct: float | None = None
    """The last estimate's size change against the reference (``pca+icp``'s scale fit)."""
    estimated_surface_offset_um: float | None = None
    """The last estimate's surface offset beneath the reference's, µm (a layer lost)."""
    matched_reference_fraction: float | None = None
    """The last estimate's share of the reference surface matched (``pca+icp``)."""
    flagged_changed: bool | None = None
    """The last estimate flagged the sample as changed (``PoseQuality.changed``)."""
    realism: Realism = "ideal"
    """The simulated scanner's realism level (SPEC §4) the trial ran at."""
    strategy: Strategy = "paper"
    """``paper`` (its law and gains, a full scan every iteration) or ``fast``."""
    patterns: dict[str, int] | None = None
    """Scans per pattern (``fast``: coarse ones while far, the reference's to verify)."""

    @property
    def false_converged(self) -> bool:
        """``converged`` with a true error norm above 3x a tolerance: a failure in every table
        (the estimate was within tolerance, the sample was not)."""
        if not self.converged:
            return False
        e = np.asarray(self.final_true_error, dtype=np.float64)
        tol_t, tol_r = self.tolerances
        return bool(
            np.linalg.norm(e[:3]) > FALSE_SUCCESS_FACTOR * tol_t
            or np.linalg.norm(e[3:]) > FALSE_SUCCESS_FACTOR * tol_r
        )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"false_converged": self.false_converged}


@dataclasses.dataclass(frozen=True)
class TrialRig:
    """A trial's simulated rig: its reference taken at the trial's reference pose, the sample
    (changed, if the trial says so) put back at its initial pose."""

    rig: SimulatedRig
    reference: Any
    """The loop's target (``session.Reference``)."""
    T_ref_true: Any
    """The sample's true pose when the reference was taken (4x4)."""
    reference_session: SessionLevels | None
    """The scanner's levels when the reference was taken (``rig`` realism; the follow-up's
    are ``rig.scanner.session``)."""

    def loop(
        self, params: ServoParams, *, clock: Any = None, scanner: OctScanner | None = None
    ) -> ServoLoop:
        """The servo loop that repositions it (``clock``: the loop's, default the rig's;
        ``scanner``: one in place of the rig's, say a test double wrapping it)."""
        return ServoLoop(
            scanner=self.rig.scanner if scanner is None else scanner,
            hexapod=self.rig.hexapod,
            T_oct_base_estimate=self.rig.calibration,
            reference=self.reference,
            params=params,
            clock=clock,
        )


def trial_rig(
    trial: Trial,
    *,
    method: Method = "pca+icp",
    preset: str = "half",
    calibration_error: CalibrationError = CalibrationError(1.0, 0.2, seed=7),
    seed: int = 0,
    base_dir: Path | None = None,
    realism: Realism = "ideal",
) -> TrialRig:
    """A fresh simulated rig set up for ``trial`` (seeded by ``seed`` and the trial's number):
    the reference taken in one scanner session, the sample put back in the next."""
    ref_name, rep_name = trial.samples()
    ref_model = _sample(ref_name, base_dir)
    rig = SimulatedRig(
        preset=preset,
        sample=ref_model,
        seed=seed + 1000 * trial.test,
        calibration_error=calibration_error,
        realism=realism,
    )
    rig.place_sample_at_pose(trial.reference())
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    T_ref_true = rig.true_T_oct_sample()
    reference = build_reference(
        scan.volume, method=method, params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    repositioned = (
        _sample(rep_name, base_dir, reference=ref_model) if rep_name != ref_name else None
    )
    # The follow-up is another day's session: its own levels, noise and drift (at ``rig``).
    reference_session = rig.scanner.session
    rig.new_session()
    rig.place_sample_at_pose(trial.initial_pose, sample=repositioned, change=trial.change)
    return TrialRig(
        rig=rig, reference=reference, T_ref_true=T_ref_true, reference_session=reference_session
    )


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
) -> TrialResult:
    """One trial in a fresh simulated rig (tolerances None: the method's defaults) at the
    scanner realism ``realism``, with the servo ``strategy``."""
    setup = trial_rig(
        trial,
        method=method,
        preset=preset,
        calibration_error=calibration_error,
        seed=seed,
        base_dir=base_dir,
        realism=realism,
    )
    rig, T_ref_true = setup.rig, setup.T_ref_true
    ref_name, rep_name = trial.samples()
    change = rig.sample.change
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
    loop = setup.loop(servo)
    result = loop.run()
    nan6 = [math.nan] * 6
    return TrialResult(
        test=trial.test,
        sample=trial.sample,
        method=method,
        converged=result.state == "converged",
        state=result.state,
        reason=result.reason,
        iterations=result.iterations,
        initial_error=result.records[0].error.tolist() if result.records else nan6,
        final_feature_error=(
            result.final_error.tolist() if result.final_error is not None else nan6
        ),
        final_true_error=pose_error(T_ref_true, rig.true_T_oct_sample()).tolist(),
        paper_initial_error=list(trial.initial_error) if trial.initial_error else None,
        wall_s=result.wall_s,
        tolerances=servo.tolerances(),
        rig_time_s=result.rig_time_s,
        repositioned_sample=rep_name if rep_name != ref_name else None,
        change=changes_json(trial.change) if trial.change else None,
        true_scale_change_pct=None if change is None else change.scale_change_pct,
        visible_fit_error=None if change is None else list(change.visible_fit_error),
        true_scale_change_axes_pct=(
            None
            if change is None or change.scale_change_axes_pct is None
            else list(change.scale_change_axes_pct)
        ),
        **_estimate_change(result.final_estimate),
        realism=realism,
        strategy=strategy,
        patterns=_pattern_counts(result.records),
    )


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
        "estimated_surface_offset_um": q.surface_offset_um,
        "matched_reference_fraction": q.matched_reference_fraction,
        "flagged_changed": q.changed,
    }


def summarize(results: Sequence[TrialResult]) -> dict[str, Any]:
    """Overall mean ± std of the per-trial means of absolute components (as the paper)."""

    def per_trial(key: str, part: slice) -> np.ndarray:
        return np.array([np.mean(np.abs(getattr(r, key)[part])) for r in results])

    t_true, r_true = (
        per_trial("final_true_error", slice(0, 3)),
        per_trial("final_true_error", slice(3, 6)),
    )
    t_feat, r_feat = (
        per_trial("final_feature_error", slice(0, 3)),
        per_trial("final_feature_error", slice(3, 6)),
    )
    return {
        "true_t_mean_mm": float(np.mean(t_true)),
        "true_t_std_mm": float(np.std(t_true)),
        "true_r_mean_deg": float(np.mean(r_true)),
        "true_r_std_deg": float(np.std(r_true)),
        "feature_t_mean_mm": float(np.mean(t_feat)),
        "feature_r_mean_deg": float(np.mean(r_feat)),
        "converged": int(sum(r.converged for r in results)),
        "false_converged": int(sum(r.false_converged for r in results)),
        "converged_within_3x_tolerance": int(
            sum(r.converged and not r.false_converged for r in results)
        ),
        "trials": len(results),
        # The worst true error of a converged trial: the figure an accuracy bound is read off.
        "converged_max_true_t_um": _stat(
            np.max, [1000 * np.linalg.norm(r.final_true_error[:3]) for r in results if r.converged]
        ),
        "converged_max_true_r_deg": _stat(
            np.max, [np.linalg.norm(r.final_true_error[3:]) for r in results if r.converged]
        ),
        "max_iterations": int(max((r.iterations for r in results), default=0)),
        "median_rig_time_s": _stat(np.median, [r.rig_time_s for r in results]),
        "min_rig_time_s": _stat(np.min, [r.rig_time_s for r in results]),
        "max_rig_time_s": _stat(np.max, [r.rig_time_s for r in results]),
        "total_compute_s": float(sum(r.wall_s for r in results)),
    }


def _stat(f: Callable[[np.ndarray], Any], values: Sequence[float]) -> float:
    return float(f(np.asarray(values, dtype=np.float64))) if len(values) else math.nan


def _fmt6(v: Sequence[float]) -> str:
    t = " ".join(f"{x:8.4f}" for x in v[:3])
    r = " ".join(f"{x:7.3f}" for x in v[3:])
    return f"{t} | {r}"


def change_label(change: dict[str, Any]) -> str:
    """One change of a trial in words: ``cut 20 % from +x``, ``shrink 3 %``..."""
    ((kind, p),) = change.items()
    if kind == "cut":
        return f"cut {100 * p['fraction']:g} % from {p['side']}"
    if kind == "shrink":
        return f"shrink {p['pct']:g} %"
    if kind == "scale":
        return "scale " + "/".join(f"{v:+g}" for v in p["pct"]) + " % (x/y/z)"
    if kind == "deform":
        return f"deform {p['amplitude_um']:g} µm rms over {p['correlation_mm']:g} mm"
    return f"erode {p['depth_um']:g} µm"


def format_table(results: Sequence[TrialResult], summary: dict[str, Any]) -> str:
    """A table in the form of TABLE II, feature and true errors side by side."""
    lines = [
        "test sample        method   rows: t_x t_y t_z (mm) | θu_x θu_y θu_z (deg)"
        "            |t| mean    |θu| mean  it compute    rig  result",
    ]
    for r in results:
        for label, vec in (
            ("initial error", r.initial_error),
            ("final feature error", r.final_feature_error),
            ("final TRUE error", r.final_true_error),
        ):
            tm = np.mean(np.abs(vec[:3]))
            rm = np.mean(np.abs(vec[3:]))
            tail = ""
            if label == "final TRUE error":
                tail = f" {r.iterations:3d} {r.wall_s:6.1f}s {r.rig_time_s:6.1f}s  {r.state}"
                if r.false_converged:
                    tail += " (FALSE: true error above 3x the tolerance; counts as a failure)"
                elif not r.converged:
                    tail += f" ({r.reason})"
            lines.append(
                f"{r.test:4d} {r.sample:13s} {r.method:8s} {label:20s} {_fmt6(vec)}"
                f"  {tm:9.4f} mm {rm:8.3f}°{tail}"
            )
        if r.change or r.repositioned_sample:
            what = [r.repositioned_sample] if r.repositioned_sample else []
            what += [change_label(c) for c in r.change or []]
            scale = (
                ""
                if r.true_scale_change_pct is None
                else f"; true scale change {r.true_scale_change_pct:+.2f} %"
            )
            seen = r.visible_fit_error
            if seen is not None and seen[1] >= 0.01:
                scale += (
                    f"; the material in view moved {seen[0]:.1f} µm / {seen[1]:.2f}° off the"
                    " rigid fit of all of it (no top-view estimate is defined better)"
                )
            lines.append(f"{'':4s} put back changed: {', '.join(what)}{scale}")
    s = summary
    lines.append(
        f"mean ± std of {s['trials']} trials: TRUE {s['true_t_mean_mm']:.4f} ± "
        f"{s['true_t_std_mm']:.4f} mm, {s['true_r_mean_deg']:.3f} ± {s['true_r_std_deg']:.3f}°;"
        f" feature {s['feature_t_mean_mm']:.4f} mm, {s['feature_r_mean_deg']:.3f}°;"
        f" converged {s['converged_within_3x_tolerance']}/{s['trials']} within 3x tolerance of"
        f" the truth ({s['false_converged']} more reported converged beyond it)"
        " (paper: 0.0516 ± 0.03 mm, 0.406 ± 0.162°)"
    )
    lines.append(
        f"rig time per trial: median {s['median_rig_time_s']:.1f} s"
        f" ({s['min_rig_time_s']:.1f}–{s['max_rig_time_s']:.1f} s; acquisitions, compute,"
        f" moves and settling); compute {s['total_compute_s']:.1f} s in all"
    )
    return "\n".join(lines)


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
