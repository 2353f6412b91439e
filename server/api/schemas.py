"""Request and response models of the REST API (pydantic 2).

Units are in the field names (mm, deg, s, µm). Requests refuse unknown fields and
NaN/Infinity; ranges are validated here so that a bad request is a 422 that names the field,
never an error deep in the servo loop. Numbers and booleans are taken as JSON says them
(``Real``, ``Whole``, ``StrictBool``): "1" or true is not a number, 2.0 not a whole number.
"""

from __future__ import annotations

import datetime as dt
import math
import unicodedata
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Strict,
    StrictBool,
    StringConstraints,
    Tag,
    model_validator,
)

from server.api.segmentation_schema import SegmentationParamsIn
from server.api.stated import (
    INVISIBLE_CATEGORIES,
    NOTES_PATTERN,
    Resolution,
    StatedPattern,
    label_pattern,
)
from server.devices.sim.change_specs import Change
from server.services.robot import Axis
from server.servo.law import AdaptiveGain
from server.servo.params import Method, ServoParams
from server.store.models import BiopsyRole, JobState, TokenRole

T = TypeVar("T")

#: A number of a request: JSON 1 or 1.5, never "1" or true (pydantic's lax mode took both as
#: 1). Strict field by field: a model's strict=True would, in the python-mode validation
#: FastAPI runs, also refuse a JSON list for a tuple and a string for an enum.
Real = Annotated[float, Strict()]
#: A whole number of a request: JSON 2, never 2.0, "2" or true.
Whole = Annotated[int, Strict()]
#: The largest id: the largest integer a double holds exactly (a JavaScript client, a JSON
#: Schema validator comparing in doubles: 2**62 + 95 was taken for 2**62 by one).
MAX_ID = 2**53 - 1
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Vec6 = tuple[Finite, Finite, Finite, Finite, Finite, Finite]
Matrix4 = list[list[float]]


def refuse_invisible(value: Any) -> Any:
    """``value`` unchanged, or ValueError naming the first invisible character (before any
    stripping: a trailing newline is refused, not silently dropped)."""
    if isinstance(value, str):
        for i, ch in enumerate(value):
            if unicodedata.category(ch) in INVISIBLE_CATEGORIES:
                what = unicodedata.name(ch, "a control character")
                raise ValueError(
                    f"holds U+{ord(ch):04X} ({what}) at position {i}: control, bidi and "
                    "zero-width characters are not allowed"
                )
    return value


def label(*, max_length: int, pattern: str | None = None) -> Any:
    """A label or name: stripped of surrounding spaces, 1..max_length characters, no
    invisible characters (``refuse_invisible``), and, when given, matching ``pattern``.
    Pydantic matches ``pattern`` with the Rust regex engine: ``^``/``$`` anchor at the very
    start and end (``$`` does not accept a trailing newline as Python's ``re`` does), but
    the match is a search, so a pattern must carry both anchors. Without one, the document
    states what the validators enforce: no invisible character, one that is not a space
    (``stated.label_pattern``)."""
    if pattern is not None and not (pattern.startswith("^") and pattern.endswith("$")):
        raise ValueError(f"a label pattern needs both anchors: {pattern!r}")
    constraints = StringConstraints(
        strip_whitespace=True, min_length=1, max_length=max_length, pattern=pattern
    )
    # The constraints first, the validator after (it wraps them, so it still runs first):
    # the other way round pydantic counted the length before stripping (a label of spaces
    # was stored as "") and left the pattern out of the document.
    if pattern is not None:  # it holds neither spaces nor invisible characters itself
        return Annotated[str, constraints, BeforeValidator(refuse_invisible)]
    return Annotated[
        str, constraints, BeforeValidator(refuse_invisible), StatedPattern(label_pattern())
    ]


Name = label(max_length=100)


#: The finest a placement's translation (mm) or rotation (deg) means anything: 1 nm, 1e-6°.
_PLACEMENT_RESOLUTION = Resolution(1e-6)


class Request(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Response(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Page(Response, Generic[T]):
    """One page of a list."""

    items: list[T]
    total: int = Field(description="items in the whole list")
    offset: int
    limit: int


class Health(Response):
    status: str
    version: str


# -- patients and samples ------------------------------------------------------------------


class PatientCreate(Request):
    external_id: label(max_length=128, pattern=r"^[\x21-\x7e]+$") = Field(  # type: ignore[valid-type]
        description="the LIMS's pseudonymous patient id (printable ASCII, no spaces)"
    )


class Patient(Response):
    id: int
    external_id: str
    created_at: dt.datetime


def _refuse_invisible_but_lines(value: Any) -> Any:
    """``refuse_invisible`` for free text: line breaks and tabs are allowed."""
    if isinstance(value, str):
        refuse_invisible(value.replace("\n", " ").replace("\t", " ").replace("\r", " "))
    return value


#: A sample's notes: free text of up to 2000 characters, line breaks allowed, no other control,
#: bidi or zero-width characters.
Notes = Annotated[
    str,
    StringConstraints(strip_whitespace=True, max_length=2000),  # before: see ``label``
    BeforeValidator(_refuse_invisible_but_lines),
    StatedPattern(NOTES_PATTERN),
]


class SampleCreate(Request):
    label: label(max_length=200)  # type: ignore[valid-type]
    kind: label(max_length=100) = Field(description="tissue type")  # type: ignore[valid-type]
    notes: Notes = Field(
        default="",
        description="free text kept with the sample (what it is, how it was prepared, what to "
        "look at); up to 2000 characters, line breaks allowed",
    )
    segmentation_params: SegmentationParamsIn | None = Field(  # type: ignore[valid-type]
        default=None,
        description="advanced, usually omitted: the surface segmentation's tuning (the "
        "defaults suit the simulator and the paper's scanner); read the set in force at GET "
        "/samples/{sample_id}/segmentation",
    )


class Sample(Response):
    """A sample (its segmentation parameters, an advanced matter, are at GET
    /samples/{sample_id}/segmentation)."""

    id: int
    patient_id: int
    label: str
    kind: str
    notes: str = Field(description="free text kept with the sample (PATCH to change it)")
    created_at: dt.datetime


class SampleUpdate(Request):
    """What may change on a sample: its notes."""

    notes: Notes = Field(description="the sample's new notes (replacing the old ones)")


# -- biopsies ------------------------------------------------------------------------------


class BiopsyAcquire(Request):
    """What to acquire: a reference (the default, also with no body) or a follow-up of one
    of the sample's references, at the pose the sample has now (no robot motion). A
    follow-up names its reference_biopsy_id; a reference has none."""

    # The model validator's rule, stated (JSON Schema 2020-12, which OpenAPI 3.1 speaks).
    model_config = ConfigDict(
        json_schema_extra={
            "if": {"properties": {"role": {"const": "follow-up"}}, "required": ["role"]},
            "then": {
                "required": ["reference_biopsy_id"],
                "properties": {"reference_biopsy_id": {"type": "integer"}},
            },
            "else": {"properties": {"reference_biopsy_id": {"type": "null"}}},
        }
    )

    role: BiopsyRole = Field(
        default=BiopsyRole.REFERENCE,
        description="'reference': a new target to reposition to later; 'follow-up': a "
        "C-scan compared with `reference_biopsy_id` (as a converged repositioning takes "
        "one when its `acquire_followup` is true)",
    )
    reference_biopsy_id: Annotated[Whole, Field(ge=1, le=MAX_ID)] | None = Field(
        default=None, description="for a follow-up (and only then): its reference biopsy"
    )
    method: Method = Field(
        default="pca+icp",
        description="for a follow-up: how its pose is estimated (a reference's is always "
        "PCA's, there being nothing yet to register onto)",
    )

    @model_validator(mode="after")
    def _reference_for_followup(self) -> BiopsyAcquire:
        followup = self.role is BiopsyRole.FOLLOW_UP
        if followup and self.reference_biopsy_id is None:
            raise ValueError(
                "a follow-up needs reference_biopsy_id: one of the sample's references"
            )
        if not followup and self.reference_biopsy_id is not None:
            raise ValueError("only a follow-up has a reference_biopsy_id; give role 'follow-up'")
        return self


class BiopsyQuality(Response):
    """How far the biopsy's pose estimate can be trusted (the figures of its estimate)."""

    model_config = ConfigDict(extra="allow")

    n_pca_points: int | None = Field(
        default=None,
        description="points the PCA estimate used: the segmented surface before the detail "
        "kept for ICP is added, so fewer than the biopsy's n_points (the one count of its "
        "stored cloud)",
    )
    eigenvalues_mm2: list[float | None] | None = Field(
        default=None, description="the cloud's covariance eigenvalues, decreasing"
    )
    eigen_ratios: list[float | None] | None = Field(
        default=None, description="λ1/λ2 and λ2/λ3: near 1, a PCA axis is not observable"
    )
    degenerate: bool | None = Field(default=None, description="two PCA axes are not observable")
    touches_fov_border: bool | None = Field(
        default=None, description="the cloud is cut off by the field of view"
    )
    icp_fitness: float | None = Field(
        default=None, description="share of the cloud matched in the reference (pca+icp)"
    )
    icp_rmse_mm: float | None = Field(default=None, description="RMS distance of ICP's matches")
    overlap_fraction: float | None = Field(
        default=None, description="share of the cloud kept by the scale fit's trimming"
    )
    scale_change_pct: float | None = Field(
        default=None, description="the sample's size change against its reference (%)"
    )
    surface_offset_um: float | None = Field(
        default=None,
        description="how far the sample's surface lies beneath its reference's along the "
        "normals, µm (> 0: a surface layer lost, < 0: gained; None where the view cannot "
        "tell)",
    )
    matched_reference_fraction: float | None = Field(
        default=None, description="share of the reference surface matched"
    )
    changed: bool | None = Field(
        default=None, description="the sample looks changed since its reference"
    )


class Biopsy(Response):
    id: int
    sample_id: int
    role: BiopsyRole
    reference_biopsy_id: int | None = Field(description="for a follow-up: its reference")
    acquired_at: dt.datetime
    acquired_by: str
    T_oct_sample: Matrix4 = Field(
        description="the estimated sample pose in the oct frame (4x4, mm): PCA's for a "
        "reference, `pose_method`'s for a follow-up; an estimate, never the simulator's truth"
    )
    pose: list[float] = Field(
        description="the same estimated pose as table2.json's 6-vector: t (mm) then θu (deg)"
    )
    pose_method: str | None = Field(
        description="how the pose was estimated: 'pca' or 'pca+icp' (None: not recorded)"
    )
    robot_q: list[float] = Field(
        description="hexapod axes X, Y, Z (mm), U, V, W (deg) as the controller reported them"
    )
    n_points: int = Field(
        description="points in the biopsy's stored surface cloud (GET …/cloud.ply; the "
        "points a comparison counts): its one point count"
    )
    quality: BiopsyQuality
    device_settings: dict[str, Any] = Field(
        description="the scan's settings (FOV, voxel size, preset, drivers, the pose "
        "method); its segmentation parameters at GET /biopsies/{id}/segmentation"
    )
    volume_sha256: str
    cloud_sha256: str
    rig_id: str = Field(description="the rig it was acquired on")
    workspace_warning: str | None = Field(
        default=None,
        description="only in the answer to an acquisition: in words, when the robot stood near "
        "a travel limit (how much room is left for repositioning, what to do); else null",
    )


class DistanceStats(Response):
    n_points: int
    mean_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    within_20um_fraction: float = Field(description="share of points within 20 µm")
    histogram_edges_mm: list[float]
    histogram_counts: list[int]


class Comparison(Response):
    """A follow-up biopsy against its reference."""

    biopsy_id: int
    reference_biopsy_id: int
    residual_error: list[float] = Field(
        description="reference − follow-up pose, the paper's sign: t (mm) then θu (deg)"
    )
    residual_translation_mm: float
    residual_rotation_deg: float
    distances: DistanceStats = Field(
        description="distance of each follow-up point to the nearest reference point"
    )
    colour_scale_mm: float = Field(
        description="the distance drawn yellow, the top of the viridis scale (purple: 0) "
        "wherever the follow-up is coloured by distance: the PLY, the 3D view, the viewer's "
        "map; the 95th percentile of the distances, at least 0.020 mm"
    )
    cloud_url: str = Field(description="the follow-up cloud coloured by distance (PLY)")


# -- servo jobs ------------------------------------------------------------------------------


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


def _tolerance_words(what: str, which: int) -> str:
    by = "; ".join(
        f"{strategy}: {', '.join(f'{v:g} ({m})' for m, v in methods.items())}"
        for strategy, methods in _tolerance_defaults(which).items()
    )
    return f"{what}; null: the strategy's and method's default ({by}; x-default-by-strategy)"


class RepositionRequest(Request):
    """Parameters of a repositioning; the defaults are the paper's (TABLE II)."""

    method: Method = "pca+icp"
    lambda_t: Gain = Field(default=3.0, description="translation gain λt (1/s)")
    lambda_r: Gain = Field(default=0.52, description="rotation gain λr (1/s)")
    control_step_s: Annotated[Real, Field(ge=MIN_CONTROL_STEP_S, le=60)] | None = Field(
        default=None,
        description="Δt; default 1/max(λt, λr). Needs λΔt below the rig's stability bound "
        "(1.80 for a 2° calibration error bound; 2 would be the bare bound of a perfect one)",
    )
    tol_t_mm: Annotated[Real, Field(ge=0.0002, le=10)] | None = Field(
        default=None,
        description=_tolerance_words("|t − t*| tolerance (mm)", 0),
        json_schema_extra={"x-default-by-strategy": _tolerance_defaults(0)},
    )
    tol_r_deg: Annotated[Real, Field(ge=0.0005, le=45)] | None = Field(
        default=None,
        description=_tolerance_words("|θu| tolerance (deg)", 1),
        json_schema_extra={"x-default-by-strategy": _tolerance_defaults(1)},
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
    strategy: Literal["paper", "fast"] = Field(
        default="paper",
        description="paper: the paper's law and gains, a scan of the reference's grid every "
        "iteration, the verdict on the mean of the last k_converged norms; fast: coarse scans "
        "while far, dead-beat steps while the estimate is trusted, the verdict from two "
        "consecutive scans on the reference's grid (pca+icp's default tolerance 5 µm / 0.05°; "
        "the gains serve only while the estimate is not trusted): several times less rig "
        "time. The console asks for fast",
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
            strategy=self.strategy,
        )


class Job(Response):
    id: int
    state: JobState
    reason: str | None
    iteration: int = Field(
        description="iterations done, a count: the trace rows and `iteration` events number "
        "each from 0, so the last of them is iteration − 1"
    )
    error: list[float] | None = Field(
        description="latest feature error, reference − current pose estimate: t (mm) then θu (deg)"
    )
    biopsy_id: int = Field(description="the reference biopsy it repositions to")
    followup_biopsy_id: int | None = Field(
        description="the follow-up biopsy acquired on convergence (None before, or with "
        "acquire_followup false)"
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


# -- robot, devices, simulator ---------------------------------------------------------------


class DeviceStatus(Response):
    name: str
    simulated: bool
    connected: bool
    fault: str | None
    state: Literal["disconnected", "connected", "ready", "active", "faulted"] = Field(
        description="where the driver is in its lifecycle: disconnected (no link), connected "
        "(link up, start-up under way), ready, active (a move or an acquisition in progress), "
        "faulted (it refuses commands until the fault is cleared; whether it is connected "
        "is still said above)"
    )


class ScanGrid(Response):
    preset: str
    shape: tuple[int, int, int]
    voxel_size_um: tuple[float, float, float]
    fov_mm: tuple[float, float, float]


class AxisRoom(Response):
    """How close one hexapod axis is to its travel limits."""

    axis: Axis
    unit: Literal["mm", "deg"]
    position: float
    min: float
    max: float
    room: float = Field(description="distance to the nearer travel limit (unit of the axis)")
    near_limit: bool = Field(description="within 10 % of the axis's range of a limit")


class RobotPose(Response):
    q: list[float] = Field(
        description="hexapod axes X, Y, Z (mm), U, V, W (deg) as the controller reports them"
    )
    T_base_platform: Matrix4
    pivot_in_base_mm: list[float]
    workspace: list[AxisRoom] = Field(description="each axis's room to its travel limits")


_JOG_MM = Annotated[Real, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
_JOG_DEG = Annotated[Real, Field(ge=-5.0, le=5.0, allow_inf_nan=False)]


class JogRequest(Request):
    """A small relative move of the platform's pivot, in the hexapod's base frame."""

    translation_mm: tuple[_JOG_MM, _JOG_MM, _JOG_MM] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[_JOG_DEG, _JOG_DEG, _JOG_DEG] = Field(
        default=(0.0, 0.0, 0.0), description="θu about the pivot, base frame"
    )


class Devices(Response):
    rig_id: str = Field(description="the rig's id (its rig file's [rig] id; 'sim' without one)")
    rig_file: str | None = Field(description="the rig file's name; None: the implicit sim rig")
    scanner: DeviceStatus
    hexapod: DeviceStatus
    grid: ScanGrid
    robot: RobotPose | None = Field(
        description="the pose the hexapod reports; None while it cannot report one (not "
        "connected, a lost link: its status says why)"
    )
    busy: str | None = Field(description="what holds the rig now, if anything")
    sample: str | None = Field(description="simulator only: the sample on the mount")


class RobotStop(Response):
    fault: str | None
    stopped_job_id: int | None = Field(
        description="the servo job this emergency stop ended; None when none was running "
        "(one that had just ended by itself is named in the message, not here)"
    )
    message: str = Field(description="what happened, in words, and what to do next")
    halt_confirmed: bool | None = Field(
        default=None,
        description="an emergency stop: the controller confirmed that no axis moves (a stop "
        "it could not confirm answers 503 halt-unconfirmed instead)",
    )
    halted_q: list[float] | None = Field(
        default=None,
        description="an emergency stop: the axes (X, Y, Z mm, U, V, W deg) the controller "
        "reported after the halt",
    )


class PlacementRequest(Request):
    """Where a person puts the sample back: a given pose (translation_mm and rotation_deg,
    |rotation_deg| under 180°) or a random one (random: true, a seed if wished)."""

    # The model validator's modes, stated (the norm of rotation_deg JSON Schema cannot say).
    model_config = ConfigDict(
        json_schema_extra={
            "if": {"properties": {"random": {"const": True}}, "required": ["random"]},
            "then": {
                "properties": {"translation_mm": {"type": "null"}, "rotation_deg": {"type": "null"}}
            },
            "else": {
                "required": ["translation_mm", "rotation_deg"],
                "properties": {
                    "translation_mm": {"type": "array"},
                    "rotation_deg": {"type": "array"},
                },
            },
        }
    )

    sample: label(max_length=64) | None = Field(  # type: ignore[valid-type]
        default=None, description="a procedural sample or an uploaded mesh; default: keep it"
    )
    translation_mm: (
        tuple[
            Annotated[Real, Field(ge=-50, le=50, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
            Annotated[Real, Field(ge=-50, le=50, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
            Annotated[Real, Field(ge=-50, le=50, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
        ]
        | None
    ) = Field(default=None, description="sample frame origin in the oct frame")
    rotation_deg: (
        tuple[
            Annotated[Real, Field(ge=-180, le=180, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
            Annotated[Real, Field(ge=-180, le=180, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
            Annotated[Real, Field(ge=-180, le=180, allow_inf_nan=False), _PLACEMENT_RESOLUTION],
        ]
        | None
    ) = Field(
        default=None,
        description="θu of the sample frame in the oct frame; its norm under 180°",
    )
    random: StrictBool = False
    seed: Annotated[Whole, Field(ge=0, le=2**32 - 1)] | None = None
    change: Annotated[list[Change], Field(max_length=8)] | None = Field(
        default=None,
        description="the sample changed since its reference, in order: e.g. "
        '[{"cut": {"fraction": 0.2, "side": "+x"}}, {"shrink": {"pct": 3}}] (cut, shrink, '
        "scale, deform, erode); applied to the reference sample, never on top of an earlier "
        "change",
    )
    new_session: StrictBool = Field(
        default=True,
        description="the sample is put back on another day: the simulated scanner starts a "
        "new session (at rig realism its brightness and noise floor drawn again, each within "
        "±6 dB, as between a reference and its follow-up); false keeps the session",
    )

    @model_validator(mode="after")
    def _one_mode(self) -> PlacementRequest:
        given = self.translation_mm is not None or self.rotation_deg is not None
        if self.random == given:
            raise ValueError(
                "give either translation_mm and rotation_deg, or random: true (with a seed)"
            )
        if given and (self.translation_mm is None or self.rotation_deg is None):
            raise ValueError("give both translation_mm and rotation_deg")
        if self.rotation_deg is not None and math.hypot(*self.rotation_deg) >= 180:
            raise ValueError("|rotation_deg| must be under 180°")
        return self


class Placement(Response):
    """Where the simulator put the sample: its truth, which the servo never sees (a biopsy's
    or a job's pose is an estimate of it)."""

    sample: str
    translation_mm: list[float] = Field(
        description="true placement: sample frame origin, oct frame (mm)"
    )
    rotation_deg: list[float] = Field(
        description="true placement: θu of the sample frame, oct frame (deg)"
    )
    T_oct_sample: Matrix4 = Field(description="true placement, 4x4 (mm)")
    visible_margin_mm: float = Field(description="distance of the surface to the FOV's faces")
    true_scale_change_pct: float | None = Field(
        default=None,
        description="for a changed sample: how much its material grew (> 0) or shrank (< 0)",
    )
    session_brightness_db: float | None = Field(
        default=None, description="the scanner session's brightness, dB from nominal (rig)"
    )
    session_noise_floor_db: float | None = Field(
        default=None, description="the scanner session's noise floor, dB from nominal (rig)"
    )


class Mesh(Response):
    name: str
    kind: str
    procedural: bool
    n_vertices: int
    n_triangles: int
    extent_mm: list[float]


# -- tokens and audit ------------------------------------------------------------------------


class TokenCreate(Request):
    name: Name
    role: TokenRole


class Token(Response):
    id: int
    name: str
    role: TokenRole
    created_at: dt.datetime
    revoked_at: dt.datetime | None


class TokenCreated(Token):
    token: str = Field(description="the secret: shown once, only its hash is stored")


class AuditEvent(Response):
    id: int
    at: dt.datetime
    actor: str
    action: str
    target: str
    detail: dict[str, Any]
    rig_id: str | None = Field(
        default=None, description="the rig it happened on (None: not a rig's, e.g. a token)"
    )
