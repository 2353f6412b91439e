"""A failed job's remedy: what a person does to the sample or its cover where the robot
cannot correct it (put it back by hand, home the robot, tilt the cover)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from server.api.schemas.base import Response
from server.servo.reach import RemedyKind

__all__ = ["AnyRemedy", "CoverRemedy", "Remedy"]


class Remedy(Response):
    """What a person should do to the sample where the robot cannot correct it: put it back
    by hand, turned and shifted so (the scanner's frame, about the sample's centre), then
    start again."""

    kind: RemedyKind = Field(
        description="replace_sample: the sample put back by hand as rotation_deg and "
        "translation_mm say (its correction is beyond the envelope or the travel from "
        "anywhere); home_robot: the robot stands too near a limit, from home it can"
    )
    rotation_deg: list[float] = Field(
        description="the turn it needs, θu in the scanner frame (deg): +z is clockwise on "
        "the en-face view (x right, y down)"
    )
    translation_mm: list[float] = Field(
        description="the shift its centre needs in the scanner frame (mm)"
    )
    why: str = Field(description="the limit the robot's correction would cross")
    words: str = Field(description="the instruction in words")


class CoverRemedy(Response):
    """What a person should do where a cover's reflection blanks the sample: tilt the cover
    (a coverslip, a liquid's surface) so that its reflection misses the fibre, then start
    again."""

    kind: Literal["tilt_cover"] = Field(
        description="tilt_cover: a cover over the sample within ~1.3° of facing the beam "
        "clips the camera and blanks the A-scans beneath it; tilt it by tilt_deg"
    )
    cover: Literal["coverslip", "liquid"] = Field(
        description="what the scan saw over the sample: a coverslip (or a glass lid), or a "
        "liquid's surface (a liquid stays level: the rig it stands on is tilted)"
    )
    tilt_deg: float = Field(
        description="the tilt to give it against the beam (deg, any direction): its "
        "reflection then misses the fibre and its faces still show"
    )
    seen_tilt_deg: float = Field(description="its tilt as the scan saw it (deg)")
    depth_mm: float = Field(description="its face's depth at the field's centre (mm)")
    saturated: float = Field(description="the share of its A-scans whose face clipped the camera")
    blanked: float = Field(description="the share of its A-scans with nothing found beneath it")
    further_tilt_deg: float | None = Field(
        default=None,
        description="a coverslip lost as the robot turned the sample: the tilt to give it "
        "further against the platform, about the platform's y axis (deg), that leaves it "
        "tilt_deg off the beam at the reference pose (null: tilt it by tilt_deg, any direction)",
    )
    reference_beam_deg: float | None = Field(
        default=None, description="its predicted angle to the beam at the reference pose (deg)"
    )
    why: str = Field(description="what the cover does, in words")
    words: str = Field(description="the instruction in words")


#: A failed job's remedy, told apart by its kind.
AnyRemedy = Annotated[Remedy | CoverRemedy, Field(discriminator="kind")]
