"""Servo jobs: a repositioning's request (gains, tolerances, strategy), the job, its
settings and its trace."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, Literal

from pydantic import Discriminator, Field, StrictBool, Tag, model_validator
from pydantic.config import JsonDict

from server.api.schemas.base import MAX_ID, Matrix4, Real, Request, Response, Whole
from server.api.schemas.remedies import AnyRemedy
from server.servo.law import AdaptiveGain, default_control_step_s, max_gain
from server.servo.params import Method, ServoParams
from server.store.models import JobState

#: Smallest gain (1/s) and control step (s) a request may give: below them a run could not
#: move in any time anyone would wait (1e-320 was accepted once).
MIN_GAIN = 1e-3
MIN_CONTROL_STEP_S = 1e-3


class AdaptiveGainIn(Request):
    """ViSP's adaptive gain λ(x) = (λ0 - λ∞) exp(-λ'0 x / (λ0 - λ∞)) + λ∞; lambda_0 must
    be at least lambda_inf."""

    lambda_0: Annotated[Real, Field(ge=MIN_GAIN, le=100)]
    lambda_inf: Annotated[Real, Field(ge=MIN_GAIN, le=100)]
    lambda_dot_0: Annotated[Real, Field(ge=MIN_GAIN, le=1e4)]

    def to_gain(self) -> AdaptiveGain:
        return AdaptiveGain(self.lambda_0, self.lambda_inf, self.lambda_dot_0)


def _gain_form(value: Any) -> str | None:
    """Which form of a gain ``value`` is: a number, an adaptive gain object, or neither (then
    the one error says both forms, not pydantic's name of each branch)."""
    if isinstance(value, dict | AdaptiveGainIn):
        return "an adaptive gain"
    if isinstance(value, bool):  # true is no number, nor is "3"
        return None
    if isinstance(value, int | float):
        return "a number"
    return None


#: The branches' tags (``a number``, ``an adaptive gain``) are not field names: a problem's
#: ``errors`` leave them out of the field (``server.api.validation_words``).
Gain = Annotated[
    Annotated[Annotated[Real, Field(ge=MIN_GAIN, le=100)], Tag("a number")]
    | Annotated[AdaptiveGainIn, Tag("an adaptive gain")],
    Discriminator(
        _gain_form,
        custom_error_type="gain_type",
        custom_error_message=f"must be a number from {MIN_GAIN:g} to 100 (1/s), or an adaptive "
        "gain object {lambda_0, lambda_inf, lambda_dot_0}",
    ),
]


_SERVO_DEFAULTS = ServoParams()


def _tolerance_defaults(which: int) -> dict[str, dict[str, float]]:
    """The tolerance a null ``tol_t_mm`` (0) or ``tol_r_deg`` (1) takes, by strategy then
    method: ``ServoParams.tolerances()``'s own, so the document (and the console's hints,
    which read it) never drift from what a job runs with."""
    return {
        strategy: {
            method: ServoParams(method=method, strategy=strategy).tolerances()[which]
            for method in ("pca+icp", "pca")
        }
        for strategy in ("paper", "fast")
    }


def _tolerance_schema(which: int) -> JsonDict:
    """The field's JSON Schema extra: ``_tolerance_defaults`` as ``x-default-by-strategy``."""
    by: JsonDict = {
        strategy: dict(methods) for strategy, methods in _tolerance_defaults(which).items()
    }
    return {"x-default-by-strategy": by}


def _tolerance_words(what: str, which: int) -> str:
    by = "; ".join(
        f"{strategy}: {', '.join(f'{v:g} ({m})' for m, v in methods.items())}"
        for strategy, methods in _tolerance_defaults(which).items()
    )
    return f"{what}; null: the strategy's and method's default ({by}; x-default-by-strategy)"


class RepositionRequest(Request):
    """Parameters of a repositioning. An empty body runs what the console runs: the fast
    strategy at its tolerances (5 µm / 0.05° for pca+icp), the paper's gains (TABLE II) for
    the steps the fast strategy leaves to them; ``strategy: "paper"`` is the paper's run."""

    method: Method = "pca+icp"
    lambda_t: Gain = Field(
        default=3.0,
        description="translation gain λt (1/s): a step corrects λt·Δt of the translation "
        "error (1: dead-beat). With Δt left to its default the larger gain's step is "
        "dead-beat whatever its value: only λr/λt and an explicit Δt change the steps",
    )
    lambda_r: Gain = Field(
        default=0.52, description="rotation gain λr (1/s): a step corrects λr·Δt of the rotation"
    )
    control_step_s: Annotated[Real, Field(ge=MIN_CONTROL_STEP_S, le=60)] | None = Field(
        default=None,
        description="Δt; default 1/max(λt, λr) (the larger gain's step dead-beat, so scaling "
        "both gains changes nothing). λΔt = 1 is a dead-beat step, above 1 each step "
        "overshoots; λΔt must stay below the rig's stability bound (1.80 for a 2° "
        "calibration error bound; 2 would be the bare bound of a perfect one)",
    )
    tol_t_mm: Annotated[Real, Field(ge=0.0002, le=10)] | None = Field(
        default=None,
        description=_tolerance_words("|t − t*| tolerance (mm)", 0),
        json_schema_extra=_tolerance_schema(0),
    )
    tol_r_deg: Annotated[Real, Field(ge=0.0005, le=45)] | None = Field(
        default=None,
        description=_tolerance_words("|θu| tolerance (deg)", 1),
        json_schema_extra=_tolerance_schema(1),
    )
    k_converged: Annotated[Whole, Field(ge=1, le=100)] = Field(
        default=_SERVO_DEFAULTS.k_converged,
        description="strategy 'paper': the iterations the verdict is judged on (the fast "
        "strategy's verdict is its own: consecutive scans on the reference's grid)",
    )
    convergence: Literal["each", "mean"] = Field(
        default=_SERVO_DEFAULTS.convergence,
        description="strategy 'paper': each of the last k_converged error norms within "
        "tolerance, or their mean norm and the last one",
    )
    k_diverging: Annotated[Whole, Field(ge=1, le=100)] = Field(
        default=_SERVO_DEFAULTS.k_diverging,
        description="strategy 'paper': growing error norms in a row that fail the job (the "
        "fast strategy judges growth per scan pattern itself)",
    )
    max_iterations: Annotated[Whole, Field(ge=1, le=1000)] = _SERVO_DEFAULTS.max_iterations
    min_points: Annotated[Whole, Field(ge=4, le=10_000_000)] = _SERVO_DEFAULTS.min_points
    acquire_followup: StrictBool = Field(
        default=True,
        description="on convergence, acquire a follow-up biopsy at the reached pose (the "
        "job's followup_biopsy_id); false ends the job without one (take it later with "
        "POST /samples/{sample_id}/biopsies, role 'follow-up')",
    )
    site_id: Annotated[Whole, Field(ge=1, le=MAX_ID)] | None = Field(
        default=None,
        description="a site marked on this reference biopsy (POST /biopsies/{id}/sites): the "
        "registration is weighted to it, so that the site comes back best where the tissue "
        "changed elsewhere, and the job reports its estimated TRE there "
        "(site_tre_estimate_um); needs method pca+icp",
    )
    strategy: Literal["paper", "fast"] = Field(
        default="fast",
        description="paper: the paper's law and gains, a scan of the reference's grid every "
        "iteration, the verdict on the mean of the last k_converged norms; fast: coarse scans "
        "while far, dead-beat steps while the estimate is trusted, the verdict from two "
        "consecutive scans on the reference's grid (pca+icp's default tolerance 5 µm / 0.05°; "
        "the gains serve only while the estimate is not trusted): several times less rig "
        "time. The default, and what the console asks for",
    )

    @model_validator(mode="after")
    def _stable(self) -> RepositionRequest:
        for name in ("lambda_t", "lambda_r"):
            g = getattr(self, name)
            if isinstance(g, AdaptiveGainIn) and not g.lambda_0 >= g.lambda_inf:
                raise ValueError(f"{name}: an adaptive gain needs lambda_0 >= lambda_inf")
        # λΔt is checked by the route against the rig's stability bound (``unstable-gains``):
        # a bare bound of 2 here would answer the same mistake with a different number.
        return self

    def gain_notes(self) -> list[str]:
        """Words on gains and a Δt sent that set the steps otherwise than their values
        suggest (a job's ``warnings``): scaled gains with Δt left to its default, a step
        beyond dead-beat, the fast strategy's own steps. None for the defaults."""
        fields = type(self).model_fields
        gains_sent = any(
            n in self.model_fields_set and getattr(self, n) != fields[n].default
            for n in ("lambda_t", "lambda_r")
        )
        params = self.to_params()
        lt, lr = max_gain(params.lambda_t), max_gain(params.lambda_r)
        notes = []
        if self.control_step_s is None:
            dt = default_control_step_s(params.lambda_t, params.lambda_r)
            if gains_sent:
                notes.append(
                    f"λt = {lt:g} and λr = {lr:g} with Δt left to its default, 1/max(λt, "
                    f"λr) = {dt:.3g} s: λt·Δt = {lt * dt:.3g} and λr·Δt = {lr * dt:.3g}, the "
                    "same steps for any gains of this ratio; set Δt (control_step_s) for the "
                    "gains to count"
                )
        else:
            dt = self.control_step_s
        for symbol, g in (("λt", lt), ("λr", lr)):
            if g * dt > 1.0 + 1e-9:
                notes.append(
                    f"{symbol}·Δt = {g * dt:.3g}: each step overshoots the goal by "
                    f"{100 * (g * dt - 1):.0f} % of the error (1 is a dead-beat step, the "
                    f"fastest without overshoot: Δt = {1 / g:.3g} s for {symbol} = {g:g})"
                )
        if self.strategy == "fast" and (gains_sent or self.control_step_s is not None):
            notes.append(
                "the fast strategy steps dead-beat while the pose estimate is trusted: λt, "
                "λr and Δt set the steps only while it is not (strategy 'paper' uses them on "
                "every step)"
            )
        return notes

    def to_params(self) -> ServoParams:
        def gain(g: float | AdaptiveGainIn) -> Any:
            return g.to_gain() if isinstance(g, AdaptiveGainIn) else float(g)

        return ServoParams(
            method=self.method,
            lambda_t=gain(self.lambda_t),
            lambda_r=gain(self.lambda_r),
            control_step_s=self.control_step_s,
            tol_t_mm=self.tol_t_mm,
            tol_r_deg=self.tol_r_deg,
            k_converged=self.k_converged,
            convergence=self.convergence,
            k_diverging=self.k_diverging,
            max_iterations=self.max_iterations,
            min_points=self.min_points,
            acquire_followup=self.acquire_followup,
            site_id=self.site_id,
            strategy=self.strategy,
        )


class FeatureError(Response):
    """The feature error with its units named (the same values as the job's ``error``
    6-vector): reference − current pose estimate, the paper's sign."""

    t_mm: list[float] = Field(description="translation t* − t, x y z in the scanner frame (mm)")
    theta_u_deg: list[float] = Field(
        description="rotation as θu (axis times angle), x y z in the scanner frame (deg)"
    )
    t_norm_um: float = Field(description="|t* − t|, the translation's length (µm)")
    rotation_deg: float = Field(description="|θu|, the angle of the rotation (deg)")

    @classmethod
    def of(cls, error: list[float] | None) -> FeatureError | None:
        """The named form of a 6-vector error (None stays None)."""
        if error is None:
            return None
        t, r = [float(v) for v in error[:3]], [float(v) for v in error[3:6]]
        return cls(
            t_mm=t,
            theta_u_deg=r,
            t_norm_um=1000.0 * math.sqrt(sum(v * v for v in t)),
            rotation_deg=math.sqrt(sum(v * v for v in r)),
        )


class Closeness(Response):
    """How close a part of the pose is: translation (µm) and rotation (deg)."""

    t_um: float = Field(description="translation, |t* − t| (µm)")
    r_deg: float = Field(description="rotation angle, |θu| (deg)")


class Job(Response):
    id: int
    state: JobState = Field(
        description="queued, running, then one end: converged (within tolerance), settled "
        "(stopped at the estimate's noise floor above the tolerance: back within bound95, "
        "which the reason says), failed, stopped or interrupted"
    )
    reason: str | None
    remedy: AnyRemedy | None = Field(
        default=None,
        description="a failed job's remedy a person can follow: set where the sample lies "
        "beyond the robot's reach (its travel or the rig's safety envelope: replace_sample, "
        "home_robot), or where a cover's reflection blanks it (tilt_cover)",
    )
    iteration: int = Field(
        description="iterations done, a count: the trace rows and `iteration` events number "
        "each from 0, so the last of them is iteration − 1"
    )
    error: list[float] | None = Field(
        description="latest feature error, reference − current pose estimate: t (mm) then θu "
        "(deg); the same with its parts named in error_named"
    )
    error_named: FeatureError | None = Field(
        description="the latest feature error (error) with its parts and units named, and "
        "their lengths; None before the first iteration"
    )
    rig_time_s: float | None = Field(
        description="the rig's seconds since the job's loop started, at its latest iteration "
        "(the last trace row's rig_time_s; its final one once ended); None before the first. "
        "A simulated rig counts the real rig's time (scans, moves) however fast it renders, "
        "so it may run ahead of the wall clock"
    )
    final_error_estimate: Closeness | None = Field(
        default=None,
        description="an ended job's final error from its last scans on the reference's grid "
        "(each moved to the end by the steps commanded after it, then averaged); None while "
        "running or with too few scans",
    )
    bound95: Closeness | None = Field(
        default=None,
        description="95 % bound on the true error at the end: the estimate plus the 95 % "
        "radius of its scatter over the last scans (t-based for their number) and of each "
        "estimate's own uncertainty, plus the steps' calibration error; what a settled job "
        "says it is back within",
    )
    bound_scans: int | None = Field(
        default=None, description="the scans final_error_estimate and bound95 came from"
    )
    site_tre_estimate_um: float | None = Field(
        default=None,
        description="for a job naming a site (site_id): its latest estimate's predicted TRE at "
        "the site's reference points, µm (the pose covariance carried to them: how well the "
        "scan pins the site down, not how far the tissue moved non-rigidly there); the final "
        "one once ended. None without a site",
    )
    biopsy_id: int = Field(description="the reference biopsy it repositions to")
    sample_id: int = Field(description="the reference biopsy's sample")
    patient_id: int = Field(description="that sample's patient")
    followup_biopsy_id: int | None = Field(
        description="the follow-up biopsy acquired on convergence or once settled (None "
        "before, or with acquire_followup false); its device_settings.servo_state says which"
    )
    params: dict[str, Any] = Field(
        description="the request's settings as the job runs them (the defaults in force "
        "filled in: tolerances, strategy); every internal one at GET /jobs/{id}/settings"
    )
    created_at: dt.datetime
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    created_by: str
    rig_id: str = Field(description="the rig that runs it")
    warnings: list[str] = Field(
        default_factory=list,
        description="what a person should know of its start, in words: e.g. the robot within "
        "10 % of an axis's range of its travel limit (the correction may need room it lacks; "
        "home the robot first); [] when none",
    )


class JobSettings(Response):
    job_id: int
    settings: dict[str, Any] = Field(
        description="advanced: every setting of the job's loop (ServoParams), the fast "
        "strategy's tuning under 'fast'"
    )


class TraceRow(Response):
    iteration: int
    time_s: float = Field(description="compute wall seconds since the job's loop started")
    rig_time_s: float | None = Field(
        default=None, description="rig seconds since the loop started (None: not recorded)"
    )
    T_oct_sample: Matrix4 = Field(description="the iteration's estimated sample pose, 4x4, mm")
    error: list[float]
    v_c: list[float] = Field(description="equivalent scanner twist: mm/s then deg/s")
    robot_q: list[float]
    n_points: int = Field(
        description="surface points kept from the iteration's C-scan: the same count as a "
        "biopsy's n_points (the cloud it stores)"
    )
    n_pca_points: int | None = Field(
        default=None,
        description="of n_points, those the PCA estimate used (the detail kept for ICP left "
        "out), as a biopsy's quality.n_pca_points; None: a trace stored before this was "
        "recorded, whose n_points is then this PCA count",
    )
    timings_s: dict[str, float]
    extra: dict[str, Any] = Field(
        description="the iteration's other figures (ICP fitness, overlap, scale change, …); "
        "'pattern' (fast strategy) names the scan's pattern: the reference's grid ('full'), a "
        "coarser one ('full/4': 4x fewer A-scans per axis) or a window of the grid around the "
        "sample ('full@i0,j0': from A-scan i0, j0)"
    )


class Trace(Response):
    job_id: int
    rows: list[TraceRow]
