"""The request model of a sample's segmentation parameters, generated from the pipeline's
own ``SegmentationParams`` dataclass (so a new or renamed parameter needs no change here)
with ranges from the unit in each name, so that the OpenAPI document states them."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    create_model,
    model_validator,
)

from server.servo.segmentation import SegmentationParams


def resolution(floor: float) -> AfterValidator:
    """Refuses a number that is not 0 but smaller in size than ``floor``."""

    def check(x: float) -> float:
        if x != 0 and abs(x) < floor:
            raise ValueError(f"{x:g} is below the resolution {floor:g}: give 0 or at least that")
        return x

    return AfterValidator(check)


# Upper bounds by the unit in a parameter's name (the pipeline's own checks come on top):
# beyond them a filter would take minutes on a full volume, or mean nothing.
_BOUNDS: tuple[tuple[str, float], ...] = (
    ("threshold", 65535),
    ("_px", 31),
    ("_vox", 1024),
    ("run_length", 256),
    ("_fraction", 1.0),
    ("_um", 10_000.0),
    ("_mm2", 100.0),
    ("_mm", 10.0),
)
_DEFAULT_BOUND = 1e6
# The finest a float parameter means anything, by unit (0 itself stays allowed): below it a
# value (1e-320, say) is noise from a fuzzer, not a setting.
_FLOORS: tuple[tuple[str, float], ...] = (
    ("_fraction", 1e-6),
    ("_um", 1e-3),
    ("_mm2", 1e-9),
    ("_mm", 1e-6),
)
_DEFAULT_FLOOR = 1e-9


def _bound(name: str) -> float:
    return next((b for suffix, b in _BOUNDS if name.endswith(suffix)), _DEFAULT_BOUND)


def _floor(name: str) -> float:
    return next((f for suffix, f in _FLOORS if name.endswith(suffix)), _DEFAULT_FLOOR)


def _constrained(hint: Any, top: float, floor: float) -> Any:
    """``hint`` (``int``, ``float``, ``bool``, ``X | None``, …) with its numbers limited to
    0..top (and a float to 0 or at least ``floor``), each strict as JSON says it ("1" or
    true is no number, 2.0 no whole number, 1 no boolean: ``server.api.schemas.Real``)."""
    if hint is bool:
        return StrictBool
    if hint is int:
        return Annotated[int, Strict(), Field(ge=0, le=int(top))]
    if hint is float:
        return Annotated[float, Strict(), Field(ge=0, le=top), resolution(floor)]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        members = [_constrained(a, top, floor) for a in typing.get_args(hint)]
        union = members[0]
        for m in members[1:]:
            union = union | m
        return union
    return hint


class _Base(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @model_validator(mode="after")
    def _pipeline_accepts(self) -> _Base:
        self.to_params()  # the dataclass's own cross-field checks (ValueError → 422)
        return self

    def to_params(self) -> SegmentationParams:
        return SegmentationParams(**self.model_dump())


def _model() -> type[_Base]:
    hints = typing.get_type_hints(SegmentationParams)
    fields: dict[str, Any] = {
        f.name: (_constrained(hints[f.name], _bound(f.name), _floor(f.name)), f.default)
        for f in dataclasses.fields(SegmentationParams)
    }
    model = create_model("SegmentationParams", __base__=_Base, **fields)
    model.__doc__ = SegmentationParams.__doc__
    return model


SegmentationParamsIn = _model()
