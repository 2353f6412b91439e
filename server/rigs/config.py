"""The rig file: one TOML file a lab writes to say what its rig is made of.

``load_rig_file(path)`` reads and validates it into a ``RigConfig`` (pydantic, every table
``extra="forbid"`` so a typo is an error, not a silently ignored setting). A file that does
not validate raises ``RigFileError``, whose message names every wrong field by its dotted
path (``hexapod.pi.port: ...``) with what is expected there; a TOML syntax error names its
line. The tables (``examples/*.toml`` shows each in use):

- ``[rig]``: the rig's ``id`` (what jobs, biopsies and metrics carry);
- ``[scanner]``: the OCT driver (``sim``, ``replay``, ``thorlabs``), the scan grid
  (``preset``) and the driver's own table;
- ``[hexapod]``: the hexapod driver (``sim``, ``pi``, ``emulator``), its pivot and home pose,
  and ``[hexapod.pi]`` / ``[hexapod.emulator]``;
- ``[calibration]``: the hand-eye calibration ``T_oct_base`` (written by ``octservo
  calibrate``; a real scanner needs it);
- ``[safety]``: the safety envelope of a repositioning (``server.servo.safety``);
- ``[segmentation]``: segmentation defaults of new samples (``SegmentationParams``).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import tomllib
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from server.devices.sim.realism import Realism
from server.estimation.segmentation import SegmentationParams
from server.servo.safety import SafetyEnvelope

__all__ = [
    "CalibrationConfig",
    "HexapodConfig",
    "RigConfig",
    "RigFileError",
    "SafetyConfig",
    "ScannerConfig",
    "load_rig_file",
    "parse_rig",
    "sim_rig_config",
]

#: A rig id: short, lowercase, safe in a URL, a file name and a metrics label.
RIG_ID_PATTERN = r"^[a-z0-9-]{1,40}$"
#: The rig id of the implicit simulated rig (``octservo serve`` without ``--rig``).
SIM_RIG_ID = "sim"
#: How far from orthonormal (and from det +1) a calibration's rotation may be: well above
#: the rounding of a written file, far below any real error.
RIGID_TOLERANCE = 1e-5

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class RigFileError(ValueError):
    """The rig file cannot be read or does not validate; the message says what and where."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# -- [rig] ---------------------------------------------------------------------------------


class RigSection(_Strict):
    id: str = Field(pattern=RIG_ID_PATTERN, description="1-40 of a-z, 0-9 and '-'")
    description: str = ""
    """Free text for people (where the rig stands, who looks after it)."""


# -- [scanner] -----------------------------------------------------------------------------


class SimScannerConfig(_Strict):
    """The simulated rig (``server.devices.sim.rig.SimulatedRig``)."""

    realism: Realism = "rig"
    sample: str = Field(default="fly", min_length=1, max_length=64)
    seed: int | None = 0
    calibration_error_deg: float = Field(default=1.0, ge=0, lt=30)
    """How far the controller's hand-eye estimate is from the simulator's truth (used when
    there is no ``[calibration]`` table)."""
    calibration_error_mm: float = Field(default=0.2, ge=0, le=10)
    calibration_error_seed: int = 7
    realtime: bool = False
    """Acquisitions and moves take their rig time in real time, as a real rig's do (a full
    C-scan 2.37 s): the loop is paced like one. False: as fast as the computer renders."""


class ReplayScannerConfig(_Strict):
    folder: Path
    """A folder of recorded volumes (``.oct``, ``.npy``+json, ``.nrrd``, OME-Zarr), served in
    name order; relative to the rig file."""
    loop: bool = False
    """Start again at the first volume after the last (else the scanner fails)."""


class ThorlabsScannerConfig(_Strict):
    device_index: int = Field(default=0, ge=0)


class ScannerConfig(_Strict):
    driver: Literal["sim", "replay", "thorlabs"] = "sim"
    preset: Literal["full", "half", "quarter"] = "half"
    """The C-scan grid (every preset covers the paper's 8 x 9 x 3.54 mm field of view)."""
    sim: SimScannerConfig | None = None
    replay: ReplayScannerConfig | None = None
    thorlabs: ThorlabsScannerConfig | None = None

    @model_validator(mode="after")
    def _driver_tables(self) -> ScannerConfig:
        _check_driver_tables(self, "scanner", ("sim", "replay", "thorlabs"), needs={"replay"})
        return self

    @property
    def sim_config(self) -> SimScannerConfig:
        return self.sim or SimScannerConfig()


# -- [hexapod] -----------------------------------------------------------------------------


class PiHexapodConfig(_Strict):
    """A PI hexapod controller (C-887 and friends) over TCP, through ``pipython``."""

    host: str = Field(min_length=1, max_length=253, description="the controller's address")
    port: int = Field(default=50000, ge=1, le=65535)
    timeout_s: Positive = 5.0
    velocity_mm_s: Positive | None = None
    """System velocity (``VLS``); None keeps the controller's."""
    reference: bool = True
    """Reference the axes at connect when they are not (``FRF``): the platform moves."""


class EmulatorHexapodConfig(_Strict):
    """The bundled GCS emulator (``server.devices.pi.emulator``) on a free loopback port,
    driven through the real PI client; its physical model is the simulator's hexapod."""

    time_scale: float = Field(default=1.0, ge=0, le=100, allow_inf_nan=False)
    """Wall time of an emulated move (travel and settling) as a share of the real hexapod's:
    1 as long, 0.1 ten times quicker, 0 at once."""
    timeout_s: Positive = 5.0
    velocity_mm_s: Positive | None = None


class HexapodConfig(_Strict):
    driver: Literal["sim", "pi", "emulator"] = "sim"
    pivot_mm: Vec3 = (0.0, 0.0, 0.0)
    """Pivot point in platform coordinates (PI's ``SPI``), mm."""
    home_q: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    """Home pose: X, Y, Z (mm), U, V, W (deg)."""
    pi: PiHexapodConfig | None = None
    emulator: EmulatorHexapodConfig | None = None

    @model_validator(mode="after")
    def _driver_tables(self) -> HexapodConfig:
        _check_driver_tables(self, "hexapod", ("pi", "emulator"), needs={"pi"})
        return self


def _check_driver_tables(
    section: ScannerConfig | HexapodConfig, name: str, tables: tuple[str, ...], *, needs: set[str]
) -> None:
    driver = section.driver
    for table in tables:
        given = getattr(section, table) is not None
        if given and table != driver:
            raise ValueError(
                f"a [{name}.{table}] table is given but {name}.driver is {driver!r}: "
                f"set driver = {table!r} or remove the table"
            )
        if not given and table == driver and table in needs:
            raise ValueError(f"{name}.driver = {driver!r} needs a [{name}.{table}] table")


# -- [calibration] -------------------------------------------------------------------------


class CalibrationConfig(_Strict):
    """The hand-eye calibration (written by ``octservo calibrate``)."""

    T_oct_base: list[list[float]]
    """The base frame in the oct frame: 4x4, row-major, mm; a rigid transform."""
    calibrated_at: dt.datetime | None = None
    residual_um: float | None = Field(default=None, ge=0)
    rotation_residual_deg: float | None = Field(default=None, ge=0)
    method: str | None = Field(default=None, max_length=64)
    n_motions: int | None = Field(default=None, ge=1)
    rotation_error_deg: float | None = Field(default=None, ge=0)
    """Simulator only: the error against its truth."""
    translation_error_um: float | None = Field(default=None, ge=0)

    @field_validator("T_oct_base")
    @classmethod
    def _rigid(cls, value: list[list[float]]) -> list[list[float]]:
        why = rigid_transform_problem(value)
        if why is not None:
            raise ValueError(why)
        return value

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.T_oct_base, dtype=np.float64)


def rigid_transform_problem(value: Any) -> str | None:
    """Why ``value`` is not a 4x4 rigid transform (orthonormal rotation of det +1, last row
    0 0 0 1), or None when it is."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return "expected a 4x4 matrix of numbers (4 rows of 4)"
    if T.shape != (4, 4):
        return f"expected a 4x4 matrix (4 rows of 4 numbers), not shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "expected finite numbers"
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_TOLERANCE):
        return f"expected a rigid transform: its last row must be [0, 0, 0, 1], not {T[3]}"
    R = T[:3, :3]
    ortho = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho > RIGID_TOLERANCE:
        return (
            "expected a rigid transform: its rotation part is not orthonormal "
            f"(|RᵀR - I| = {ortho:.2g}; a scale or shear is not a hand-eye calibration)"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > RIGID_TOLERANCE:
        return f"expected a rigid transform: its rotation's determinant is {det:.6g}, not +1"
    return None


# -- [safety] ------------------------------------------------------------------------------

_DEFAULT_SAFETY = SafetyEnvelope()


class SafetyConfig(_Strict):
    """``server.servo.safety.SafetyEnvelope``, field for field, plus the hexapod's speed."""

    max_offset_mm: Positive = _DEFAULT_SAFETY.max_offset_mm
    """Workspace: largest excursion of each of X, Y, Z from where a job started (mm)."""
    max_offset_deg: Positive = _DEFAULT_SAFETY.max_offset_deg
    max_step_mm: Positive = _DEFAULT_SAFETY.max_step_mm
    max_step_deg: Positive = _DEFAULT_SAFETY.max_step_deg
    calibration_error_deg: float = Field(default=_DEFAULT_SAFETY.calibration_error_deg, ge=0, lt=30)
    """Bound on the hand-eye calibration's rotation error (the stability margin)."""
    calibration_error_mm: float = Field(default=_DEFAULT_SAFETY.calibration_error_mm, ge=0)
    max_contraction: float = Field(default=_DEFAULT_SAFETY.max_contraction, gt=0, lt=1)
    max_velocity_mm_s: Positive | None = None
    """A PI hexapod's system velocity is capped at this (``VLS``); None: the driver's."""

    @model_validator(mode="after")
    def _envelope(self) -> SafetyConfig:
        self.envelope()  # its own cross-field checks
        return self

    def envelope(self) -> SafetyEnvelope:
        fields = {f.name for f in dataclasses.fields(SafetyEnvelope)}
        return SafetyEnvelope(**{k: v for k, v in self.model_dump().items() if k in fields})


# -- [segmentation] ------------------------------------------------------------------------


def _segmentation_model() -> type[BaseModel]:
    """A strict pydantic model of ``SegmentationParams``: every field optional (a rig file
    gives only what differs), types checked, unknown names refused."""
    hints = typing.get_type_hints(SegmentationParams)
    fields: dict[str, Any] = {
        f.name: (hints[f.name], f.default) for f in dataclasses.fields(SegmentationParams)
    }
    return create_model("SegmentationDefaults", __base__=_Strict, **fields)


SegmentationDefaults = _segmentation_model()


def _segmentation_checks(value: BaseModel) -> BaseModel:
    SegmentationParams(**value.model_dump())  # the pipeline's own cross-field checks
    return value


# -- the whole file ------------------------------------------------------------------------


class RigConfig(_Strict):
    rig: RigSection
    scanner: ScannerConfig = ScannerConfig()
    hexapod: HexapodConfig = HexapodConfig()
    calibration: CalibrationConfig | None = None
    safety: SafetyConfig = SafetyConfig()
    segmentation: SegmentationDefaults = SegmentationDefaults()  # type: ignore[valid-type]
    _path: Path | None = PrivateAttr(default=None)

    @field_validator("segmentation")
    @classmethod
    def _segmentation(cls, value: BaseModel) -> BaseModel:
        return _segmentation_checks(value)

    @model_validator(mode="after")
    def _drivers_agree(self) -> RigConfig:
        if self.scanner.driver == "sim" and self.hexapod.driver == "pi":
            raise ValueError(
                "scanner.driver = 'sim' sees only the simulator's hexapod, not a real one: "
                "set hexapod.driver to 'sim' or 'emulator', or use a real scanner"
            )
        return self

    @property
    def path(self) -> Path | None:
        """The file it was loaded from (None when built in code)."""
        return self._path

    @property
    def rig_id(self) -> str:
        return self.rig.id

    @property
    def real_scanner(self) -> bool:
        return self.scanner.driver != "sim"

    def segmentation_overrides(self) -> dict[str, Any]:
        """The segmentation parameters the file sets (what new samples start from)."""
        return self.segmentation.model_dump(exclude_unset=True)  # type: ignore[no-any-return]

    def resolve_paths(self, base_dir: Path) -> RigConfig:
        """Relative paths (the replay folder) made relative to ``base_dir`` (the file's)."""
        replay = self.scanner.replay
        if replay is None or replay.folder.is_absolute():
            return self
        replay = replay.model_copy(update={"folder": (base_dir / replay.folder).resolve()})
        scanner = self.scanner.model_copy(update={"replay": replay})
        return self.model_copy(update={"scanner": scanner})


def sim_rig_config(
    *,
    rig_id: str = SIM_RIG_ID,
    preset: str = "half",
    sample: str = "fly",
    realism: str = "rig",
    seed: int | None = 0,
    calibration_error_deg: float = 1.0,
    calibration_error_mm: float = 0.2,
    calibration_error_seed: int = 7,
    realtime: bool = False,
    safety: SafetyEnvelope | None = None,
) -> RigConfig:
    """The all-simulated rig ``octservo serve`` runs without ``--rig``."""
    env = safety or SafetyEnvelope()
    return RigConfig.model_validate(
        {
            "rig": {"id": rig_id},
            "scanner": {
                "driver": "sim",
                "preset": preset,
                "sim": {
                    "realism": realism,
                    "sample": sample,
                    "seed": seed,
                    "calibration_error_deg": calibration_error_deg,
                    "calibration_error_mm": calibration_error_mm,
                    "calibration_error_seed": calibration_error_seed,
                    "realtime": realtime,
                },
            },
            "safety": dataclasses.asdict(env),
        }
    )


# -- loading -------------------------------------------------------------------------------


def _expected(model: type[BaseModel] | None) -> str:
    if model is None:
        return ""
    return f" (expected one of: {', '.join(model.model_fields)})"


def _model_at(loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The model a location's last part belongs to (for an unknown field's alternatives)."""
    model: type[BaseModel] | None = RigConfig
    for part in loc[:-1]:
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            return None
        ann = model.model_fields[part].annotation
        candidates = [ann, *typing.get_args(ann)]
        model = next(
            (c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None
        )
    return model


def format_errors(exc: ValidationError) -> list[str]:
    """One line per wrong field: ``dotted.path: what is wrong (what is expected)``."""
    lines = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        kind = err["type"]
        given = err.get("input")
        if loc and isinstance(loc[-1], int) and kind == "missing":  # a list too short
            where = ".".join(str(p) for p in loc[:-1])
            lines.append(f"{where}: too few values (item {loc[-1] + 1} is missing)")
            continue
        where = ".".join(str(p) for p in loc) or "(the file)"
        if kind == "extra_forbidden":
            what = f"unknown field{_expected(_model_at(loc))}"
        elif kind == "missing":
            what = "required but missing"
        elif kind == "string_pattern_mismatch" and loc == ("rig", "id"):
            what = f"expected 1-40 of a-z, 0-9 and '-' (got {given!r})"
        else:
            what = err["msg"].removeprefix("Value error, ")
            if kind == "value_error" and (where == "(the file)" or f"{where}." in what):
                lines.append(what)  # the message names its fields itself
                continue
            if not isinstance(given, dict) and kind != "value_error":
                what += f" (got {given!r})"
        lines.append(f"{where}: {what}")
    return lines


def parse_rig(data: dict[str, Any], *, source: str = "rig file") -> RigConfig:
    """Validate a parsed rig file; RigFileError naming every wrong field."""
    try:
        return RigConfig.model_validate(data)
    except ValidationError as exc:
        lines = format_errors(exc)
        raise RigFileError(
            f"{source}: {len(lines)} wrong field{'s' if len(lines) > 1 else ''}:\n  "
            + "\n  ".join(lines)
        ) from None


def load_rig_file(path: str | Path) -> RigConfig:
    """Read and validate a rig file (relative paths in it are relative to the file)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise RigFileError(f"{path}: no such rig file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigFileError(f"{path}: cannot read the rig file ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"{path}: not valid TOML: {exc}") from None
    config = parse_rig(data, source=str(path)).resolve_paths(path.resolve().parent)
    config._path = path.resolve()
    return config
