"""The situational artefacts of a simulated scanner session (issue 21), as a trial file's
``artefacts``, ``POST /api/v1/sim/placement``'s ``artefacts`` and a sim rig file's
``[scanner.sim.artefacts]`` give them:

``{"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}], "cover": {"kind": "coverslip", "z_mm":
1.5, "tilt_deg": 1.0}, "motion": {"vibration_um": 1.0, "vibration_hz": 10.0, "settle_um":
4.0, "creep_um_per_min": 1.0}, "mirror": true}``

Every key optional; an unknown key is refused in words that name it and the keys allowed.
Validated specs only (frozen); what they do to a volume is ``artefact_lines`` (fixed lines)
and ``artefact_covers`` (the cover, the mirror). ``motion`` is validated and passed through
(``RigScan.artefacts``): motion within a C-scan acts on it.

Conventions: ``depth_mm`` from the top of the A-scan (zero delay, z = 0 of the oct frame);
``db`` over the session's noise floor (the line's mean, noise included, against the floor's
mean); ``z_mm`` the height of the interface's TOP face above the platform's top surface
(the beam meets it first), along the platform's normal; ``tilt_deg`` turns the interface
about the platform's y axis (its height grows along the platform's +x).
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, model_validator

from server.devices.presets import PRESETS

#: Numbers as JSON says them: "3" or true is not a number (as ``change_specs``).
Real = Annotated[float, Strict()]
#: The A-scan's depth range, the same for every preset (1024 x 3.46 µm = 3.543 mm).
DEPTH_RANGE_MM = min(p.fov_mm[2] for p in PRESETS.values())
#: A fixed line's level over the floor: above it (0 dB is the floor itself), at most the top
#: of the display window (60 dB over the nominal floor).
MAX_LINE_DB = 60.0
#: Thickness of a coverslip (#1: 0.13-0.16 mm) and of a glass-bottom dish's bottom (#1.5:
#: 0.16-0.19 mm), mm.
COVERSLIP_MM = 0.15
DISH_GLASS_MM = 0.17
#: Group refractive indices at 1325 nm: crown glass (BK7 1.50 phase, 1.52 group; the issue's
#: 1.52) and water (1.32 phase, 1.34 group; the issue's 1.33).
N_GLASS = 1.52
N_WATER = 1.33
#: A glass's tilt against the platform at most (a 5.9 mm shim under a 22 mm coverslip).
MAX_TILT_DEG = 15.0


class _Spec(BaseModel):
    """A part of the artefacts object: unknown keys refused naming the key and the allowed
    ones (a ValueError, so every caller's error words carry the message as it is)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    _what: ClassVar[str] = "the artefacts"

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = [k for k in data if k not in cls.model_fields]
            if unknown:
                names = ", ".join(repr(k) for k in unknown)
                allowed = ", ".join(cls.model_fields)
                key = "key" if len(unknown) == 1 else "keys"
                raise ValueError(f"unknown {key} {names} in {cls._what}; the keys are: {allowed}")
        return data


class FixedLine(_Spec):
    """A line at a fixed depth in every A-scan: a fixed-pattern line (a reflection in the
    optics, the spectrometer's fixed pattern), deterministic within a session."""

    _what: ClassVar[str] = "a fixed line"

    depth_mm: Real = Field(
        ge=0.0, lt=DEPTH_RANGE_MM, description="from the top of the A-scan (zero delay), mm"
    )
    db: Real = Field(
        gt=0.0,
        le=MAX_LINE_DB,
        description="its mean level over the session's noise floor (noise included), dB",
    )


class Cover(_Spec):
    """A flat specular interface spanning the field, fixed to the platform: ``coverslip`` (a
    0.15 mm glass slab over the sample, top face at ``z_mm``), ``dish`` (a 0.17 mm glass
    bottom the platform is made of: its top face at ``z_mm``, default 0.17, its bottom on the
    platform's metal), ``liquid`` (a liquid surface at ``z_mm`` over an immersed sample; it
    stays level under gravity, only its height follows the platform: ``artefact_covers``)."""

    _what: ClassVar[str] = "the cover"

    kind: Literal["coverslip", "dish", "liquid"]
    z_mm: Real | None = Field(
        default=None,
        ge=0.0,
        le=10.0,
        description="height of its top face above the platform, mm (a dish: default 0.17)",
    )
    tilt_deg: Real = Field(
        default=0.0,
        ge=-MAX_TILT_DEG,
        le=MAX_TILT_DEG,
        description="tilt about the platform's y axis, deg (a liquid stays level as the "
        "platform tilts: its surface's tilt about the hexapod base's y, a base not set level)",
    )

    @model_validator(mode="after")
    def _height(self) -> Cover:
        if self.z_mm is None:
            if self.kind != "dish":
                raise ValueError(f"a {self.kind} needs z_mm (its height above the platform, mm)")
            object.__setattr__(self, "z_mm", DISH_GLASS_MM)
        thick = self.thickness_mm
        if self.kind != "liquid" and self.top_mm < thick:
            raise ValueError(
                f"a {self.kind}'s glass is {thick} mm thick: its top face (z_mm) must be at "
                f"least {thick} mm above the platform, got {self.top_mm:g}"
            )
        return self

    @property
    def top_mm(self) -> float:
        """Height of the top face above the platform (mm)."""
        return DISH_GLASS_MM if self.z_mm is None else float(self.z_mm)

    @property
    def thickness_mm(self) -> float:
        """The glass's thickness; a liquid fills everything from its surface down."""
        return {"coverslip": COVERSLIP_MM, "dish": DISH_GLASS_MM}.get(self.kind, self.top_mm)

    @property
    def index(self) -> float:
        """Group refractive index of the layer."""
        return N_WATER if self.kind == "liquid" else N_GLASS


class Motion(_Spec):
    """Motion within a C-scan (each A-scan at its own time): table vibration, the hexapod's
    settling after a move, slow creep. The keys given replace the rig's defaults
    (``RigRealism.motion``, ``ScanMotion.with_overrides``); the others keep them."""

    _what: ClassVar[str] = "the motion"

    vibration_um: Real = Field(
        default=0.0, ge=0.0, le=100.0, description="rms along the beam, µm (lateral: half)"
    )
    vibration_hz: Real = Field(default=0.0, ge=0.0, le=10_000.0, description="frequency, Hz")
    settle_um: Real = Field(
        default=0.0, ge=0.0, le=100.0, description="settling oscillation after a move, µm"
    )
    creep_um_per_min: Real = Field(default=0.0, ge=0.0, le=1000.0, description="µm/min")


class Artefacts(_Spec):
    """The situational artefacts of a session (every key optional; ``{}``: none)."""

    _what: ClassVar[str] = "the artefacts"

    fixed_lines: tuple[FixedLine, ...] = Field(default=(), max_length=16)
    cover: Cover | None = None
    motion: Motion | None = None
    mirror: Annotated[bool, Strict()] = Field(
        default=False,
        description="the complex-conjugate image: what lies above zero delay folds back",
    )

    @property
    def empty(self) -> bool:
        """Nothing to add to the session's volumes."""
        return (
            not self.fixed_lines and self.cover is None and self.motion is None and not self.mirror
        )

    def as_given(self) -> dict[str, Any]:
        """The object as it was given (keys not given left out): what a demo JSON records."""
        return self.model_dump(mode="json", exclude_unset=True)


NO_ARTEFACTS = Artefacts()
_ADAPTER: TypeAdapter[Artefacts] = TypeAdapter(Artefacts)


def parse_artefacts(value: Any) -> Artefacts:
    """An ``Artefacts`` from a mapping (or itself); pydantic's ValidationError if wrong."""
    if isinstance(value, Artefacts):
        return value
    return _ADAPTER.validate_python({} if value is None else value)
