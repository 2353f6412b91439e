"""The summary of a domain run (``octservo demo --random-putbacks N``, issue 24's Show): the
share of trials within 10 µm / 0.1° of the truth, per shape and in all, the false converged
(``TrialResult.false_converged``: converged with a true error beyond 3x the tolerance), and
every failure's reason, grouped (its numbers left out) with the shapes it struck.

A trial counts as *within bound* when it ended ``converged`` (a verdict the pathologist acts
on), its true error on the DoF its shape determines is within the bound and every DoF the
reference leaves undetermined was reported with a bound its truth keeps. Where a trial is
truly within the bound whatever its state is counted apart (``truly_within_at_end``)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["BOUND_R_DEG", "BOUND_T_MM", "domain_summary", "format_domain", "within_bound"]

#: The issue's bound on the true error (mm, deg).
BOUND_T_MM = 0.010
BOUND_R_DEG = 0.1
_NUMBER = re.compile(r"[-+−]?\d+(?:\.\d+)?")


def _judged_norms(trial: dict[str, Any]) -> tuple[float, float]:
    """(µm, deg) of the true error on the DoF the shape determines."""
    e = trial.get("true_determined_error") or trial["final_true_error"]
    v = np.asarray(e, dtype=np.float64)
    return 1000.0 * float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))


def _truly_within(trial: dict[str, Any]) -> bool:
    t_um, r_deg = _judged_norms(trial)
    bounds_hold = all(u["holds"] for u in trial.get("undetermined") or [])
    return t_um <= 1000.0 * BOUND_T_MM and r_deg <= BOUND_R_DEG and bounds_hold


def within_bound(trial: dict[str, Any]) -> bool:
    """Converged, and within the bound on the DoF its shape determines (the module's rule)."""
    return trial["state"] == "converged" and _truly_within(trial)


def failure_group(trial: dict[str, Any]) -> str:
    """What a trial outside the bound came to, its numbers left out (so that like groups)."""
    if trial["state"] == "converged":
        t_um, r_deg = _judged_norms(trial)
        what = "FALSE converged" if trial["false_converged"] else "converged"
        return (
            f"{what}, truly {t_um:.1f} µm / {r_deg:.3f}° off: beyond the domain's "
            f"{1000.0 * BOUND_T_MM:.0f} µm / {BOUND_R_DEG:g}°"
        )
    return f"{trial['state']}: " + _NUMBER.sub("#", trial["reason"])


def _shape_row(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    ok = sum(within_bound(r) for r in rows)
    judged = [_judged_norms(r) for r in rows if within_bound(r)]
    return {
        "trials": n,
        "within_bound": ok,
        "share_within_bound": ok / n if n else float("nan"),
        "truly_within_at_end": sum(_truly_within(r) for r in rows),
        "false_converged": sum(bool(r["false_converged"]) for r in rows),
        "undetermined_reported": sum(bool(r.get("undetermined")) for r in rows),
        "hand_replacements": {
            str(k): sum(r["hand_replacements"] == k for r in rows)
            for k in sorted({r["hand_replacements"] for r in rows})
        },
        "median_rig_time_s": float(np.median([r["rig_time_s"] for r in rows])) if n else None,
        "worst_within_um": max((t for t, _ in judged), default=None),
        "worst_within_deg": max((d for _, d in judged), default=None),
    }


def domain_summary(trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The run's summary from its trials' JSON (``TrialResult.to_json``)."""
    shapes = sorted({t["sample"] for t in trials})
    failures: dict[str, dict[str, Any]] = {}
    for t in trials:
        if within_bound(t):
            continue
        group = failures.setdefault(failure_group(t), {"count": 0, "shapes": {}, "tests": []})
        group["count"] += 1
        group["shapes"][t["sample"]] = group["shapes"].get(t["sample"], 0) + 1
        group["tests"].append(t["test"])
    return {
        "bound": {"t_um": 1000.0 * BOUND_T_MM, "r_deg": BOUND_R_DEG},
        "all": _shape_row(trials),
        "shapes": {s: _shape_row([t for t in trials if t["sample"] == s]) for s in shapes},
        "failures": dict(sorted(failures.items(), key=lambda kv: -kv[1]["count"])),
    }


def format_domain(summary: dict[str, Any]) -> str:
    """The per-shape table, the totals and the failures grouped by reason."""
    b = summary["bound"]
    lines = [
        f"domain run: within {b['t_um']:g} µm / {b['r_deg']:g}° of the truth (converged, on the"
        " DoF the shape determines, every undetermined DoF's bound holding)",
        f"{'shape':14s} {'n':>4s} {'within':>6s} {'share':>7s} {'truly':>5s} {'FALSE':>5s}"
        f" {'undet':>5s} {'hands 0/1/2':>11s} {'med rig':>8s}  worst within",
    ]
    for name, row in [*summary["shapes"].items(), ("all", summary["all"])]:
        hands = "/".join(str(row["hand_replacements"].get(str(k), 0)) for k in range(3))
        worst = (
            "-"
            if row["worst_within_um"] is None
            else f"{row['worst_within_um']:.1f} µm / {row['worst_within_deg']:.3f}°"
        )
        lines.append(
            f"{name:14s} {row['trials']:4d} {row['within_bound']:6d}"
            f" {100 * row['share_within_bound']:6.1f}% {row['truly_within_at_end']:5d}"
            f" {row['false_converged']:5d} {row['undetermined_reported']:5d} {hands:>11s}"
            f" {row['median_rig_time_s']:7.1f}s  {worst}"
        )
    lines.append("failures by reason:" if summary["failures"] else "failures: none")
    for why, group in summary["failures"].items():
        shapes = ", ".join(f"{s} {n}" for s, n in sorted(group["shapes"].items()))
        tests = ",".join(str(t) for t in group["tests"][:12])
        more = "…" if len(group["tests"]) > 12 else ""
        lines.append(f"  {group['count']:3d} x {why} [{shapes}; tests {tests}{more}]")
    return "\n".join(lines)
