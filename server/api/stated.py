"""Rules the request validators enforce, stated in the OpenAPI document too (issue 22: a
rule a client cannot read is one it cannot keep, and a generated client or a fuzzer sends
what the document allows).

- ``StatedPattern``: a string's ``pattern`` that ``refuse_invisible`` and a stripped
  ``min_length`` already enforce (in words that name the character): pydantic holds a field
  to one ``pattern`` only, with the Rust engine's own Unicode tables, so this one is stated,
  not enforced twice. ``label_pattern`` and ``NOTES_PATTERN`` are built from this Python's
  Unicode database, the one ``refuse_invisible`` reads.
- ``Resolution``: a number that is 0 or at least ``floor`` in size, enforced and stated
  (``not``: strictly between -floor and floor but 0).
"""

from __future__ import annotations

import dataclasses
import functools
import unicodedata
from typing import Any

from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema

__all__ = [
    "INVISIBLE_CATEGORIES",
    "NOTES_PATTERN",
    "Resolution",
    "StatedPattern",
    "label_pattern",
]

#: Unicode categories no label may hold: controls (C0, DEL, C1: NUL, newlines, escapes),
#: format characters (bidi overrides such as U+202E, zero-width U+200B-U+200F, U+2060,
#: U+FEFF), surrogates, line and paragraph separators. They hide or reorder what a person
#: reads in the console, the audit trail or a log line, and break headers.
INVISIBLE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})
#: What stripping removes around a label that is not invisible already: the space separators.
_SPACES = frozenset({"Zs"})


def _escaped(code: int) -> str:
    # \uXXXX reads alike in ECMA-262, Python's re and Rust's regex; a character beyond the
    # BMP is written as itself (ECMA-262 reads it so in unicode mode, as JSON Schema does).
    return f"\\u{code:04X}" if code <= 0xFFFF else chr(code)


@functools.cache
def char_class(categories: frozenset[str], *, keep: str = "") -> str:
    """A regex character class body of every code point in ``categories`` but ``keep``;
    surrogates left out (no JSON text holds one: a body must be UTF-8)."""
    ranges: list[list[int]] = []
    for code in range(0x110000):
        if 0xD800 <= code <= 0xDFFF or chr(code) in keep:
            continue
        if unicodedata.category(chr(code)) in categories:
            if ranges and ranges[-1][1] == code - 1:
                ranges[-1][1] = code
            else:
                ranges.append([code, code])
    return "".join(_escaped(a) if a == b else f"{_escaped(a)}-{_escaped(b)}" for a, b in ranges)


def label_pattern() -> str:
    """A label as ``schemas.label`` takes it: no invisible character, and one that is not a
    space (a label of spaces is empty once stripped)."""
    invisible = char_class(INVISIBLE_CATEGORIES)
    spaces = char_class(_SPACES)
    return f"^[^{invisible}]*[^{invisible}{spaces}][^{invisible}]*$"


#: Free text (a sample's notes): no invisible character but tabs and line breaks.
NOTES_PATTERN = f"^[^{char_class(INVISIBLE_CATEGORIES, keep=chr(9) + chr(10) + chr(13))}]*$"


@dataclasses.dataclass(frozen=True)
class StatedPattern:
    """``Annotated`` metadata: ``pattern`` in the string's JSON schema (see the module)."""

    pattern: str

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        out = handler(schema)
        out["pattern"] = self.pattern
        return out


@dataclasses.dataclass(frozen=True)
class Resolution:
    """``Annotated`` metadata: a number that is 0 or at least ``floor`` in size (below it a
    value, 1e-320 say, is a fuzzer's noise, not a setting), enforced and stated."""

    floor: float

    def _check(self, x: float) -> float:
        if x != 0 and abs(x) < self.floor:
            raise ValueError(
                f"{x:g} is below the resolution {self.floor:g}: give 0 or at least that"
            )
        return x

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(self._check, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        out = handler(schema)
        # Not (between -floor and floor, and not 0): a "not", which client generators leave
        # alone (an anyOf with a const 0 became the field's type in openapi-python-client).
        out["not"] = {
            "exclusiveMinimum": -self.floor,
            "exclusiveMaximum": self.floor,
            "not": {"const": 0},
        }
        return out
