"""The rules the request validators enforce are the ones the OpenAPI document states (issue
22: 12 were enforced and not stated): for values at and around each rule's edge, the
document's JSON schema and the server's validation agree. Deterministic; the fuzzing in
``test_api_fuzz.py`` checks the same on generated requests."""

from __future__ import annotations

import re
import unicodedata
from typing import Any

import jsonschema_rs
import pytest
from pydantic import BaseModel, TypeAdapter, ValidationError

from server.api import schemas
from server.api.middleware import IDEMPOTENCY_KEY_PATTERN
from server.api.segmentation_schema import SegmentationParamsIn
from server.api.stated import INVISIBLE_CATEGORIES, NOTES_PATTERN, char_class, label_pattern
from server.devices.sim.change_specs import Change


def _accepts(validate: Any, value: Any) -> bool:
    try:
        validate(value)
    except (ValidationError, ValueError):
        return False
    return True


def _agree(model: type[BaseModel], field: str, values: list[Any], **others: Any) -> None:
    """For each value of ``field``: the model's JSON schema and its validation agree."""
    schema = jsonschema_rs.validator_for(model.model_json_schema())
    for value in values:
        body = others | {field: value}
        stated, enforced = schema.is_valid(body), _accepts(lambda b: model(**b), body)
        assert stated == enforced, (model.__name__, field, value, stated, enforced)


def test_the_invisible_characters_are_the_categories() -> None:
    one = re.compile(f"[{char_class(INVISIBLE_CATEGORIES)}]")
    for code in range(0x110000):
        if 0xD800 <= code <= 0xDFFF:
            continue  # no JSON text holds a lone surrogate
        c = chr(code)
        assert bool(one.fullmatch(c)) == (unicodedata.category(c) in INVISIBLE_CATEGORIES), hex(
            code
        )


TEXTS = ["", " ", "\u3000", "\u00a0", "a", " a ", "a b", "a\u200bb", "\u202eab", "x\n", "\tx", "é"]


@pytest.mark.parametrize("text", TEXTS)
def test_a_label_is_what_its_pattern_says(text: str) -> None:
    take = TypeAdapter(schemas.label(max_length=10)).validate_python
    assert bool(re.fullmatch(label_pattern(), text)) == _accepts(take, text), repr(text)


@pytest.mark.parametrize("text", [*TEXTS, "line\r\nbreaks\tand tabs"])
def test_notes_are_what_their_pattern_says(text: str) -> None:
    take = TypeAdapter(schemas.Notes).validate_python
    assert bool(re.fullmatch(NOTES_PATTERN, text)) == _accepts(take, text), repr(text)


def test_an_idempotency_key_is_what_its_pattern_says() -> None:
    for code in range(0x300):
        key = f"k{chr(code)}"
        assert bool(re.fullmatch(IDEMPOTENCY_KEY_PATTERN, key)) == (
            key.isascii() and key.isprintable()
        ), hex(code)


def test_the_segmentation_parameters_state_the_pipelines_rules() -> None:
    ints = [-1, 0, 1, 2, 3, 4, 31, 32, 255, 256, 257]
    floats = [-1e-9, 0.0, 1e-12, 1e-9, 1e-7, 1e-6, 1e-3, 0.5, 1.0, 1.5, 10.0, 1e4, 1e7]
    kinds = [str(f.annotation) for f in SegmentationParamsIn.model_fields.values()]
    assert sum("int" in k for k in kinds) >= 8 and sum("float" in k for k in kinds) >= 10
    for name, field in SegmentationParamsIn.model_fields.items():
        if name == "strong_threshold":  # above threshold (cross-field): the description's
            _agree(SegmentationParamsIn, name, [91, 200, 65535, 65536, None], threshold=90)
        elif field.annotation is bool:
            _agree(SegmentationParamsIn, name, [True, False])
        elif field.annotation is int:  # no strong_threshold: threshold may be any then
            _agree(SegmentationParamsIn, name, ints, strong_threshold=None)
        elif "float" in str(field.annotation):
            _agree(SegmentationParamsIn, name, floats)


def test_a_placement_states_its_resolution_and_modes() -> None:
    pose = {"rotation_deg": [0, 0, 10]}
    values = [0, -0.0, 1e-9, -1e-9, 1e-6, -1e-6, 3.5, 50, 50.5]
    _agree(schemas.PlacementRequest, "translation_mm", [[v, 0, 0] for v in values], **pose)
    _agree(schemas.PlacementRequest, "random", [True, False], seed=3)
    _agree(schemas.PlacementRequest, "random", [True, False], **pose, translation_mm=[0, 0, 0])


def test_a_follow_up_and_only_one_names_its_reference() -> None:
    for role in ("reference", "follow-up"):
        _agree(schemas.BiopsyAcquire, "reference_biopsy_id", [None, 1], role=role)


def test_a_change_states_its_bounds() -> None:
    values = [[-20, 0, 0], [-19.9, 0, 0], [0, 19.99, 0], [0, 0, 20], [0, 0, 25]]
    _agree(Change, "scale", [{"pct": v} for v in values])
    _agree(Change, "deform", [{"amplitude_um": 5, "seed": s} for s in (-1, 0, 7, 2**32)])
