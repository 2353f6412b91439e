"""Data shipped with the package: the paper's TABLE II as ``table2.json``."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any


def table2_text() -> str:
    """The paper's trials file (the schema ``octservo demo --trials-file`` reads)."""
    return resources.files(__name__).joinpath("table2.json").read_text()


def paper_trials() -> list[dict[str, Any]]:
    """The paper's trials as plain dicts (mm, deg; see the file's ``units``)."""
    return json.loads(table2_text())["trials"]
