"""Data shipped with the package: the paper's TABLE II as ``table2.json``, the changed-sample
trials (issue 9) as ``changed.json`` and samples put back partly outside the field of view
(issue 11) as ``offset.json``, samples put back turned 25–35° about z (issue 24) as
``turned.json``, each situational artefact alone and combined (issue 21) as ``artefacts.json``,
tissue slabs and biopsy cores (issue 24, point 1) as ``shapes.json``, changes combined (cut,
shrunk, flattened, eroded at once; issue 24, point 3) as ``combined.json``, changed samples
with a marked site (issue 23) as ``sites.json``, all of the schema
``octservo demo --trials-file`` reads."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

#: The built-in trial sets (``octservo demo --trials NAME``) and their files.
TRIAL_SETS: dict[str, str] = {
    "paper": "table2.json",
    "changed": "changed.json",
    "offset": "offset.json",
    "turned": "turned.json",
    "artefacts": "artefacts.json",
    "shapes": "shapes.json",
    "combined": "combined.json",
    "sites": "sites.json",
}


def trials_text(name: str = "paper") -> str:
    """A built-in trials file: ``paper`` (TABLE II) or ``changed`` (samples that changed)."""
    if name not in TRIAL_SETS:
        raise ValueError(f"unknown trial set {name!r}; choose one of {', '.join(TRIAL_SETS)}")
    return resources.files(__name__).joinpath(TRIAL_SETS[name]).read_text()


def table2_text() -> str:
    """The paper's trials file (the schema ``octservo demo --trials-file`` reads)."""
    return trials_text("paper")


def paper_trials() -> list[dict[str, Any]]:
    """The paper's trials as plain dicts (mm, deg; see the file's ``units``)."""
    return json.loads(table2_text())["trials"]


def changed_trials() -> list[dict[str, Any]]:
    """The changed-sample trials as plain dicts (each with its ``change`` list)."""
    return json.loads(trials_text("changed"))["trials"]
