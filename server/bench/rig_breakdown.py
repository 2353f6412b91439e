"""A trial's rig time by cause and acquisition kind (``rig_time_breakdown_s``,
``acquisitions``), from its clock's ledger, and a set's medians of them (issue 27)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from server.devices.clock import RIG_TIME_CAUSES, RigTimeLedger

__all__ = ["Timed", "breakdown_json", "breakdown_line", "median_breakdown", "stat"]


class Timed(Protocol):
    """A trial's result as far as its rig time goes (``trial_result.TrialResult``)."""

    @property
    def rig_time_breakdown_s(self) -> dict[str, float] | None: ...

    @property
    def acquisitions(self) -> dict[str, dict[str, float]] | None: ...


def breakdown_json(spent: RigTimeLedger) -> dict[str, Any]:
    """A trial's ``rig_time_breakdown_s`` and ``acquisitions`` from its clock's ledger."""
    return {
        "rig_time_breakdown_s": {c: float(spent.seconds[c]) for c in RIG_TIME_CAUSES},
        "acquisitions": {
            kind: {"count": int(n), "seconds": float(s)}
            for kind, (n, s) in sorted(spent.acquisitions.items())
        },
    }


def median_breakdown(results: Sequence[Timed]) -> dict[str, Any]:
    """Per cause, and per acquisition kind its count and seconds, the set's medians (a trial
    without a kind counts 0 of it); empty where no trial has a breakdown."""
    rows = [r for r in results if r.rig_time_breakdown_s is not None]
    if not rows:
        return {}
    kinds = sorted({k for r in rows for k in r.acquisitions or {}})

    def of(r: Timed, kind: str, key: str) -> float:
        return float((r.acquisitions or {}).get(kind, {}).get(key, 0.0))

    return {
        "median_rig_time_breakdown_s": {
            c: stat(np.median, [(r.rig_time_breakdown_s or {})[c] for r in rows])
            for c in RIG_TIME_CAUSES
        },
        "median_acquisitions": {
            k: {
                "count": stat(np.median, [of(r, k, "count") for r in rows]),
                "seconds": stat(np.median, [of(r, k, "seconds") for r in rows]),
            }
            for k in kinds
        },
    }


def breakdown_line(s: dict[str, Any]) -> str | None:
    """The report's line of the set's median breakdown (None without one)."""
    parts = s.get("median_rig_time_breakdown_s")
    if not parts:
        return None
    causes = ", ".join(f"{c} {v:.2f} s" for c, v in parts.items())
    kinds = "; ".join(
        f"{k} {a['count']:g} x, {a['seconds']:.2f} s" for k, a in s["median_acquisitions"].items()
    )
    return f"rig time per trial, median of each part: {causes} (acquisitions: {kinds})"


def stat(f: Callable[[np.ndarray], Any], values: Sequence[float]) -> float:
    """``f`` of ``values`` as a float (NaN for none)."""
    return float(f(np.asarray(values, dtype=np.float64))) if len(values) else math.nan
