"""The changes a sample may have gone through since its reference, as a trials file or a
request gives them (``{"cut": {"fraction": 0.2, "side": "+x"}}``, …): validated specs only.
What they do to a mesh is ``changes``."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, model_validator

Side = Literal["+x", "-x", "+y", "-y", "+z", "-z"]
#: Numbers as JSON says them: "3" or true is not a number, 3.0 not a whole number (the API's
#: requests take changes: ``server.api.schemas.Real``).
Real = Annotated[float, Strict()]
Whole = Annotated[int, Strict()]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Cut(_Spec):
    """Remove ``fraction`` of the enclosed volume from one side (``-z`` is the visible top:
    z points down); the cut face is closed."""

    fraction: Real = Field(gt=0.0, lt=0.9)
    side: Side


class Shrink(_Spec):
    """Isotropic shrinkage about the material's centroid; ``pct`` > 0 makes it smaller."""

    pct: Real = Field(gt=-20.0, lt=20.0)


_ScalePct = Annotated[Real, Field(gt=-20.0, lt=20.0)]


class Scale(_Spec):
    """Anisotropic size change about the material's centroid along the sample frame's x, y, z
    (% each; negative shrinks)."""

    pct: tuple[_ScalePct, _ScalePct, _ScalePct]


class Deform(_Spec):
    """A smooth random displacement field (Gaussian covariance of length ``correlation_mm``),
    its rigid part (mean, best-fit rotation) removed, scaled so that its RMS over the material
    is ``amplitude_um``: the truth stays (to second order) the reference's frame."""

    amplitude_um: Real = Field(gt=0.0, le=200.0)
    correlation_mm: Real = Field(default=1.0, ge=0.05, le=20.0)
    seed: Whole = Field(default=0, ge=0, le=2**32 - 1)


class Erode(_Spec):
    """Remove a surface layer ``depth_um`` thick (vertices move inward along their normals);
    parts thinner than twice the depth (a fly's 24 µm wings at > 12 µm) go whole."""

    depth_um: Real = Field(gt=0.0, le=100.0)


class Change(_Spec):
    """One change: exactly one of its keys, e.g. ``{"shrink": {"pct": 3}}``."""

    model_config = ConfigDict(json_schema_extra={"minProperties": 1, "maxProperties": 1})

    cut: Cut | None = None
    shrink: Shrink | None = None
    scale: Scale | None = None
    deform: Deform | None = None
    erode: Erode | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> Change:
        given = [k for k in KINDS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"a change has exactly one of {', '.join(KINDS)} (got {given or 'none'}), "
                'e.g. {"cut": {"fraction": 0.2, "side": "+x"}}'
            )
        return self

    @property
    def kind(self) -> str:
        return next(k for k in KINDS if getattr(self, k) is not None)

    @property
    def spec(self) -> _Spec:
        return getattr(self, self.kind)


KINDS: tuple[str, ...] = ("cut", "shrink", "scale", "deform", "erode")
MOTION_KINDS = frozenset({"shrink", "scale", "deform"})
_CHANGE_LIST = TypeAdapter(list[Change])


def parse_changes(value: Any) -> list[Change]:
    """A change list from JSON-like data (one change alone is accepted too); raises
    pydantic's ValidationError with the offending entry and field."""
    if isinstance(value, dict | Change):
        value = [value]
    return _CHANGE_LIST.validate_python(value)


def changes_json(changes: list[Change]) -> list[dict[str, Any]]:
    """The change list as written in a trials file (only the given key of each change)."""
    return [{c.kind: c.spec.model_dump()} for c in changes]
