"""Pydantic's validation errors in words a person can act on.

Each error becomes (where, what to send instead): ``("body.tol_t_mm", "must be ≤ 10 (mm), got
50")``. Pydantic's own messages name internal things (a union's branches by type,
``constrained-float`` or ``AdaptiveGainIn``; a body's model class) and call a string's
characters "items"; these say what the request must hold. Only numbers and booleans are
echoed back: a string may be huge, or a secret pasted into the wrong field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

#: The unit a field's name ends with (the API's naming rule: units in names).
_UNIT_SUFFIXES = (
    ("_mm", "mm"),
    ("_um", "µm"),
    ("_deg", "deg"),
    ("_s", "s"),
    ("_bytes", "bytes"),
    ("_pct", "%"),
)
#: Gains: 1/s (λ'0, the adaptive gain's slope, has no unit of its own here).
_GAIN_FIELDS = frozenset({"lambda_t", "lambda_r", "lambda_0", "lambda_inf"})
#: At most this many errors are spelled out in a problem's ``detail`` (all are in ``errors``).
DETAIL_MAX_ERRORS = 3


def is_branch_tag(part: object) -> bool:
    """Whether a ``loc`` element names a union's branch, not a field: pydantic names one by
    its type (``constrained-float``, a model's class ``AdaptiveGainIn``) or by its ``Tag``
    (``a number``). The API's field names are snake_case (``T_oct_sample`` included)."""
    if not isinstance(part, str):
        return False
    if not part.isidentifier():
        return True
    return part[0].isupper() and "_" not in part


#: The console's words for a request's fields (its forms' labels, web/js/actions.js): a
#: problem's ``errors`` name them beside the field, so that a form can say which of its own
#: fields to change.
FORM_LABELS: dict[str, str] = {
    "lambda_t": "Translation gain λt",
    "lambda_r": "Rotation gain λr",
    "control_step_s": "Control step Δt",
    "tol_t_mm": "Translation tolerance",
    "tol_r_deg": "Rotation tolerance",
    "k_converged": "Iterations within tolerance",
    "k_diverging": "Growing iterations to fail",
    "max_iterations": "Most iterations",
}


def label_of(field: str) -> str | None:
    """The form's label of a problem's field (``body.lambda_t.lambda_0``: the gain's), None
    where no form names it."""
    parts = field.split(".")
    return FORM_LABELS.get(parts[1]) if len(parts) > 1 and parts[0] == "body" else None


#: Where a parameter is: its name follows as the client sent it (``header.Last-Event-ID``).
_PARAMETER_PLACES = frozenset({"path", "query", "header", "cookie"})


def field_of(loc: Sequence[Any]) -> str:
    """``body.lambda_t.lambda_0`` for pydantic's ``loc``, without union branch names (a
    parameter's own name is kept whatever it is: ``header.Last-Event-ID``)."""
    kept = 2 if loc and loc[0] in _PARAMETER_PLACES else 1
    parts = [*loc[:kept], *(p for p in loc[kept:] if not is_branch_tag(p))]
    return ".".join(str(p) for p in parts) or "request"


def _unit(loc: Sequence[Any]) -> str | None:
    names = [p for p in loc if isinstance(p, str) and not is_branch_tag(p)]
    if not names:
        return None
    name = names[-1]
    if name in _GAIN_FIELDS:
        return "1/s"
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return None


def number(value: int | float) -> str:
    """``10`` for 10.0, ``0.0002``, ``1e+07``: a bound as a person writes it (an int as it
    is)."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _got(value: Any, *, json_value: bool = False) -> str:
    """What was sent, without echoing a string, a list or an object (a number's text is
    echoed; in a JSON body, ``json_value``, marked as the string it is: "1" is no 1)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            return "a number too large to represent" if not math.isnan(value) else "NaN"
        return number(value)
    if isinstance(value, str):
        if _numeric(value):  # a query's or a path's number (a secret is seldom one)
            return f'the string "{value.strip()}"' if json_value else value.strip()
        return f"a string of {len(value)} characters" if len(value) else "an empty string"
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)} items"
    return "a value of another type"


def _numeric(text: str) -> bool:
    if len(text) > 32:
        return False
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", "≥"),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "≤"),
}
_TYPE_WORDS = {
    "float_parsing": "a number",
    "float_type": "a number",
    "int_parsing": "a whole number",
    "int_type": "a whole number",
    "int_from_float": "a whole number",
    "bool_parsing": "true or false",
    "bool_type": "true or false",
    "string_type": "a string",
    "list_type": "a list (a JSON array)",
    "tuple_type": "a list (a JSON array)",
    "dict_type": "a JSON object",
    "model_type": "a JSON object",
    "model_attributes_type": "a JSON object",
    "finite_number": "a finite number",
}


def words(error: Mapping[str, Any]) -> str:
    """What is wrong with one field and what it must be, e.g. "must be ≤ 10 (mm), got 50"."""
    kind = str(error.get("type", ""))
    ctx: Mapping[str, Any] = error.get("ctx") or {}
    loc = error.get("loc", ())
    value = error.get("input")
    unit = _unit(loc)
    in_unit = f" ({unit})" if unit else ""
    in_body = tuple(loc[:1]) == ("body",)
    if kind in _BOUNDS:
        key, sign = _BOUNDS[kind]
        return f"must be {sign} {number(ctx[key])}{in_unit}, got {_got(value)}"
    if kind in _TYPE_WORDS:
        return f"must be {_TYPE_WORDS[kind]}{in_unit}, got {_got(value, json_value=in_body)}"
    if kind in ("too_short", "too_long", "string_too_short", "string_too_long"):
        what = "characters" if isinstance(value, str) else "items"
        if kind.endswith("too_short"):
            limit = int(ctx.get("min_length", 1))
            if limit == 1:
                return "must not be empty" if what == "characters" else "must hold at least 1 item"
            return f"must be at least {limit} {what} long, got {_got(value)}"
        return f"must be at most {int(ctx.get('max_length', 0))} {what} long, got {_got(value)}"
    if kind == "literal_error" or kind == "enum":
        return f"must be {ctx.get('expected', 'one of the documented values')}"
    if kind == "string_pattern_mismatch":
        return f"must match the pattern {ctx.get('pattern', '')} (see the field's description)"
    if kind == "missing":
        return "is required"
    if kind == "extra_forbidden":
        return "is not a field of this request: remove it (the fields are listed at /docs)"
    if kind == "value_error":
        return str(error.get("msg", "is invalid")).removeprefix("Value error, ")
    if kind == "json_invalid":
        return "is not valid JSON"
    message = str(error.get("msg", "is invalid"))
    if not message[1:2].isupper():  # "Input should…" → "input should…", not "JSON…"
        message = message[:1].lower() + message[1:]
    if kind.endswith("_type"):  # a custom type error (a union's forms): say what was sent
        return f"{message}, got {_got(value, json_value=in_body)}"
    return message


def detail(errors: Sequence[tuple[str, str]]) -> str:
    """A problem's ``detail`` for (field, words) pairs: the first few, spelled out."""
    firsts = list(dict.fromkeys(errors))[:DETAIL_MAX_ERRORS]
    parts = [f"{field}: {what}" for field, what in firsts]
    more = len(dict.fromkeys(errors)) - len(firsts)
    tail = f"; and {more} more (see errors)" if more > 0 else ""
    return "invalid request: " + "; ".join(parts) + tail
