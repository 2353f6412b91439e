"""The rig: its devices, the robot's pose and room, a jog, an emergency stop; the simulator's
placements and sample meshes."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Field, StrictBool, model_validator

from server.api.schemas.base import Matrix4, Real, Request, Response, Whole
from server.api.schemas.text import Label
from server.api.stated import Resolution
from server.devices.sim.artefacts import Artefacts
from server.devices.sim.change_specs import Change
from server.services.robot import Axis

#: The finest a placement's translation (mm) or rotation (deg) means anything: 1 nm, 1e-6°.
_PLACEMENT_RESOLUTION = Resolution(1e-6)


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

    sample: Annotated[str, Label(64)] | None = Field(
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
    artefacts: Artefacts | None = Field(
        default=None,
        description="what the scanner's volumes show of the situation from now on (rig "
        'realism): e.g. {"fixed_lines": [{"depth_mm": 0.2, "db": 12.0}], "cover": {"kind": '
        '"coverslip", "z_mm": 1.5, "tilt_deg": 1.0}, "mirror": true} (keys: fixed_lines, '
        "cover, motion, mirror); {} clears them; default: keep those in force",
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
    artefacts: dict[str, Any] = Field(
        default_factory=dict, description="the artefacts in force, as given ({}: none)"
    )


class NewSessionRequest(Request):
    """A new session of the simulated scanner (optional body: no body draws the rig's next)."""

    seed: Annotated[Whole, Field(ge=0, le=2**32 - 1)] | None = Field(
        default=None,
        description="the session's draws (its brightness, noise floor, noise, drift); "
        "default: the rig's next session (a seeded rig replays its sessions)",
    )


class SimSession(Response):
    """The simulated scanner's session now: what its volumes show of the day's levels."""

    session_brightness_db: float | None = Field(
        description="the session's brightness, dB from nominal (rig realism; None at ideal, "
        "whose scanner has no session levels)"
    )
    session_noise_floor_db: float | None = Field(
        description="the session's noise floor, dB from nominal (rig realism; None at ideal)"
    )


class Mesh(Response):
    name: str
    kind: str
    procedural: bool
    n_vertices: int
    n_triangles: int
    extent_mm: list[float]
