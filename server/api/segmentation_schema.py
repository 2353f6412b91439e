"""The request model of a sample's segmentation parameters, generated from the pipeline's
own ``SegmentationParams`` dataclass (so a new or renamed parameter needs no change here)
with ranges from the unit in each name, so that the OpenAPI document states them."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from server.servo.segmentation import SegmentationParams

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


def _bound(name: str) -> float:
    return next((b for suffix, b in _BOUNDS if name.endswith(suffix)), _DEFAULT_BOUND)


def _constrained(hint: Any, top: float) -> Any:
    """``hint`` (``int``, ``float``, ``X | None``, …) with its numbers limited to 0..top."""
    if hint in (int, float):
        return Annotated[hint, Field(ge=0, le=int(top) if hint is int else top)]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        members = [_constrained(a, top) for a in typing.get_args(hint)]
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
        f.name: (_constrained(hints[f.name], _bound(f.name)), f.default)
        for f in dataclasses.fields(SegmentationParams)
    }
    model = create_model("SegmentationParams", __base__=_Base, **fields)
    model.__doc__ = SegmentationParams.__doc__
    return model


SegmentationParamsIn = _model()
