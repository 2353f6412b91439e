"""Writing a calibration into a rig file: the ``[calibration]`` table, updated in place.

``tomlkit`` keeps everything else of the file as the lab wrote it (comments, order, layout);
the table itself is replaced key by key, so a comment on a key that stays is kept too. The new
file is written beside the old one and renamed over it (``server.core.files``), so a crash
leaves the old file or the new one, never half of either. The result is checked against the
rig file's own schema before anything is written.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit
from tomlkit.items import Table

from server.calibration.result import CalibrationResult
from server.core.files import atomic_write_bytes

#: Keys of ``[calibration]`` this writer owns (the rig file's schema: server.rigs.config).
CALIBRATION_KEYS = (
    "T_oct_base",
    "calibrated_at",
    "method",
    "n_motions",
    "residual_um",
    "rotation_residual_deg",
    "rotation_error_deg",
    "translation_error_um",
)


def _matrix(T: np.ndarray) -> Any:
    """The 4x4 as an array of rows, one row a line (readable, diffable)."""
    rows = tomlkit.array()
    for row in np.asarray(T, dtype=np.float64):
        inner = tomlkit.array()
        inner.extend(float(round(v, 12)) for v in row)
        rows.append(inner)
    rows.multiline(True)
    return rows


def calibration_values(result: CalibrationResult) -> dict[str, Any]:
    """What goes into ``[calibration]`` (the errors only where a simulator knew the truth)."""
    at = result.calibrated_at.astimezone(dt.UTC).replace(microsecond=0)
    values: dict[str, Any] = {
        "T_oct_base": _matrix(result.T_oct_base),
        "calibrated_at": at,
        "method": result.method,
        "n_motions": len(result.motions) - 1,
        "residual_um": round(result.residual_um, 3),
        "rotation_residual_deg": round(result.rotation_residual_deg, 5),
    }
    if result.rotation_error_deg is not None:
        values["rotation_error_deg"] = round(result.rotation_error_deg, 5)
    if result.translation_error_um is not None:
        values["translation_error_um"] = round(result.translation_error_um, 3)
    return values


def updated_text(text: str, result: CalibrationResult) -> str:
    """``text`` (a rig file) with its ``[calibration]`` table set to ``result``."""
    doc = tomlkit.parse(text)
    table = doc.get("calibration")
    if not isinstance(table, Table):
        if table is not None:
            raise ValueError("the rig file's 'calibration' is not a table")
        table = tomlkit.table()
        table.comment("hand-eye calibration, written by `octservo calibrate`")
        doc.add(tomlkit.nl())
        doc.add("calibration", table)
    values = calibration_values(result)
    for key in CALIBRATION_KEYS:
        if key in values:
            table[key] = values[key]
        elif key in table:
            del table[key]  # e.g. a simulator's errors left over: not true of this result
    return tomlkit.dumps(doc)


def write_calibration(path: str | Path, result: CalibrationResult) -> None:
    """Set the ``[calibration]`` table of the rig file ``path`` to ``result``, in place and
    atomically, keeping the rest of the file (comments included). Raises FileNotFoundError,
    ValueError when the file is not TOML or the updated file would not load."""
    from server.rigs.config import RigFileError, parse_rig

    p = Path(path).resolve()  # a symlinked rig file: update its target, keep the link
    text = p.read_text(encoding="utf-8")
    try:
        new = updated_text(text, result)
    except tomlkit.exceptions.ParseError as exc:
        raise ValueError(f"{p}: not a TOML file ({exc})") from None
    try:  # never write a file that `serve --rig` would refuse
        parse_rig(tomlkit.parse(new).unwrap(), source=str(p))
    except RigFileError as exc:
        raise ValueError(f"{p}: the updated rig file would not load: {exc}") from None
    atomic_write_bytes(p, new.encode("utf-8"), overwrite=True)
