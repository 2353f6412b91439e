"""The table of a set of ``octservo demo`` trials in the form of the paper's TABLE II: each
trial's initial, feature and true errors with its verdict and what was changed, then the
summary's lines (``trial_result.summarize``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.bench.rig_breakdown import breakdown_line
from server.bench.trial_result import SITE_TRE_MARGIN_UM, TrialResult

__all__ = ["change_label", "format_table"]


def _bound_words(u: dict[str, Any]) -> str:
    """An undetermined DoF's bound against the truth, for the table."""
    holds = "holds" if u["holds"] else "BROKEN"
    return f"{u['dof']}: ± {u['bound']:.2f}, truth {u['true']:+.2f}: {holds}"


def _bound_tail(r: TrialResult) -> str:
    """A trial's 95 % bound against the truth, for the table."""
    if r.bound95_t_um is None or r.bound95_r_deg is None:
        return ""
    holds = "holds" if r.bound_holds else "BROKEN"
    return f" [95 % bound ±{r.bound95_t_um:.1f} µm ±{r.bound95_r_deg:.3f}°: {holds}]"


def _fmt6(v: Sequence[float]) -> str:
    t = " ".join(f"{x:8.4f}" for x in v[:3])
    r = " ".join(f"{x:7.3f}" for x in v[3:])
    return f"{t} | {r}"


def change_label(change: dict[str, Any]) -> str:
    """One change of a trial in words: ``cut 20 % from +x``, ``shrink 3 %``..."""
    ((kind, p),) = change.items()
    if kind == "cut":
        return f"cut {100 * p['fraction']:g} % from {p['side']}"
    if kind == "shrink":
        return f"shrink {p['pct']:g} %"
    if kind == "scale":
        return "scale " + "/".join(f"{v:+g}" for v in p["pct"]) + " % (x/y/z)"
    if kind == "deform":
        return f"deform {p['amplitude_um']:g} µm rms over {p['correlation_mm']:g} mm"
    return f"erode {p['depth_um']:g} µm"


def _site_words(r: TrialResult) -> str:
    """A site trial's TRE line for the table."""
    ok = "within" if r.site_within_floor else "BEYOND"
    weighted = "weighted to it" if r.site_weighted else "not weighted"
    est = "" if r.site_tre_estimate_um is None else f", estimated {r.site_tre_estimate_um:.1f}"
    return (
        f"{'':4s} site TRE ({weighted}): {r.site_tre_rms_um:.1f} µm rms, p95"
        f" {r.site_tre_p95_um:.1f}, lateral {r.site_tre_lateral_um:.1f}, depth"
        f" {r.site_tre_depth_um:.1f}{est}; floor {r.site_tre_floor_um:.1f}: {ok} floor +"
        f" {SITE_TRE_MARGIN_UM:g} µm"
    )


def format_table(results: Sequence[TrialResult], summary: dict[str, Any]) -> str:
    """A table in the form of TABLE II, feature and true errors side by side."""
    lines = [
        "test sample        method   rows: t_x t_y t_z (mm) | θu_x θu_y θu_z (deg)"
        "            |t| mean    |θu| mean  it compute    rig  result",
    ]
    for r in results:
        lines += _error_lines(r)
        if r.change or r.repositioned_sample:
            lines.append(_change_line(r))
        if r.artefacts:
            lines.append(f"{'':4s} put back with artefacts: {json.dumps(r.artefacts)}")
        lines += _cover_tilt_lines(r)
        if r.site_tre_rms_um is not None:
            lines.append(_site_words(r))
    return "\n".join(lines + _summary_lines(summary))


def _error_lines(r: TrialResult) -> list[str]:
    """A trial's initial, final feature and final true error rows, the last with its
    iterations, times and verdict."""
    lines = []
    for label, vec in (
        ("initial error", r.initial_error),
        ("final feature error", r.final_feature_error),
        ("final TRUE error", r.final_true_error),
    ):
        tm = np.mean(np.abs(vec[:3]))
        rm = np.mean(np.abs(vec[3:]))
        tail = ""
        if label == "final TRUE error":
            tail = f" {r.iterations:3d} {r.wall_s:6.1f}s {r.rig_time_s:6.1f}s  {r.state}"
            tail += _bound_tail(r)
            if r.false_converged:
                tail += " (FALSE: true error above 3x the tolerance; counts as a failure)"
            elif r.undetermined:
                tail += " (" + "; ".join(_bound_words(u) for u in r.undetermined) + ")"
            elif not r.converged:
                tail += f" ({r.reason})"
        lines.append(
            f"{r.test:4d} {r.sample:13s} {r.method:8s} {label:20s} {_fmt6(vec)}"
            f"  {tm:9.4f} mm {rm:8.3f}°{tail}"
        )
    return lines


def _change_line(r: TrialResult) -> str:
    """What a trial's put-back changed of the sample (or which sample it put back)."""
    what = [r.repositioned_sample] if r.repositioned_sample else []
    what += [change_label(c) for c in r.change or []]
    scale = (
        ""
        if r.true_scale_change_pct is None
        else f"; true scale change {r.true_scale_change_pct:+.2f} %"
    )
    seen = r.visible_fit_error
    if seen is not None and seen[1] >= 0.01:
        scale += (
            f"; the material in view moved {seen[0]:.1f} µm / {seen[1]:.2f}° off the"
            " rigid fit of all of it (no top-view estimate is defined better)"
        )
    return f"{'':4s} put back changed: {', '.join(what)}{scale}"


def _cover_tilt_lines(r: TrialResult) -> list[str]:
    """The covers the operator tilted in a trial (a tilt_cover remedy followed)."""
    lines = []
    for t in r.cover_tilts or []:
        further = t.get("asked_further_tilt_deg")
        asked = (
            f"{t['asked_tilt_deg']:.1f}°"
            if further is None
            else f"{further:+.1f}° further on the platform"
        )
        lines.append(
            f"{'':4s} the operator tilted the {t['cover']} from {t['from_tilt_deg']:+.1f}° to"
            f" {t['to_tilt_deg']:+.1f}° (asked {asked}), then {t['then']}"
        )
    return lines


def _summary_lines(s: dict[str, Any]) -> list[str]:
    """The summary's lines under the table: the paper's means, the bound's coverage, the
    covers tilted, the rig time and its breakdown."""
    lines = [
        f"mean ± std of {s['trials']} trials: TRUE {s['true_t_mean_mm']:.4f} ± "
        f"{s['true_t_std_mm']:.4f} mm, {s['true_r_mean_deg']:.3f} ± {s['true_r_std_deg']:.3f}°;"
        f" feature {s['feature_t_mean_mm']:.4f} mm, {s['feature_r_mean_deg']:.3f}°;"
        f" converged {s['converged_within_3x_tolerance']}/{s['trials']} within 3x tolerance of"
        f" the truth ({s['false_converged']} more reported converged beyond it)"
        " (paper: 0.0516 ± 0.03 mm, 0.406 ± 0.162°)"
    ]
    c = s["bound_coverage"]
    share = "-" if c["share"] is None else f"{100 * c['share']:.0f} %"
    moved = (
        f"; apart, {c['moved_material_held']}/{c['moved_material_trials']} whose material "
        "moved (no rigid truth)"
        if c["moved_material_trials"]
        else ""
    )
    lines.append(
        f"95 % bound: the truth within it in {c['held']}/{c['trials_with_bound']} trials with "
        f"one ({share}){moved}; {s['settled']} settled (back within their bound, above "
        "tolerance)"
    )
    tilted = s.get("cover_tilted", {})
    if sum(tilted.values()):
        lines.append(
            f"cover tilted by the operator (a tilt_cover remedy) in {sum(tilted.values())} "
            "trials: " + ", ".join(f"{n} {state}" for state, n in tilted.items())
        )
    lines.append(
        f"rig time per trial: median {s['median_rig_time_s']:.1f} s"
        f" ({s['min_rig_time_s']:.1f}–{s['max_rig_time_s']:.1f} s; acquisitions, compute,"
        f" moves and settling); compute {s['total_compute_s']:.1f} s in all"
    )
    breakdown = breakdown_line(s)
    if breakdown is not None:
        lines.append(breakdown)
    return lines
