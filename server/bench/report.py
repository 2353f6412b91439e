"""The soak benchmark's report: the counts and the memory verdict over all rounds, the
human table and the JSON file."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.live import peak_rss_mb
from server.bench.verdict import BAD_KINDS, SoakRow, error_norms, outcome


def summarize(
    rows: Sequence[SoakRow], *, warmup: int, max_growth_mb: float, rss_start_mb: float
) -> dict[str, Any]:
    """Counts, the worst true error among converged jobs, and the memory verdict."""
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[outcome(r)] = outcomes.get(outcome(r), 0) + 1
    converged = [
        n
        for r in rows
        if r.state == "converged" and r.verdict != "lost" and (n := error_norms(r.true_error))
    ]
    rss = np.array([r.rss_mb or 0.0 for r in rows])
    after = float(rss[warmup - 1])
    tail = rss[warmup - 1 :]
    slope = float(np.polyfit(np.arange(len(tail)), tail, 1)[0]) * 100 if len(tail) > 1 else 0.0
    growth = float(rss[-1]) - after
    lost = sum(r.verdict == "lost" for r in rows)
    false_converged = sum(r.verdict == "false-converged" for r in rows)
    return {
        "outcomes": dict(sorted(outcomes.items())),
        "refused": sum(r.verdict == "refused" for r in rows),
        "lost": lost,
        "false_converged": false_converged,
        "max_true_error_converged": {
            "t_mm": max(n["t_mm"] for n in converged),
            "r_deg": max(n["r_deg"] for n in converged),
        }
        if converged
        else None,
        "rss_mb": {
            "start": rss_start_mb,
            "after_warmup": after,
            "end": float(rss[-1]),
            "peak": max(peak_rss_mb(), float(rss.max())),
        },
        "rss_growth_mb": growth,
        "rss_slope_mb_per_100_jobs": slope,
        "max_rss_growth_mb": max_growth_mb,
        "memory_flat": growth <= max_growth_mb,
        "ok": lost == 0 and false_converged == 0 and growth <= max_growth_mb,
    }


def format_table(doc: dict[str, Any]) -> str:
    """The human summary: one line per kind of request, the flagged rounds, memory."""
    jobs = doc["jobs"]
    kinds = ["default", *(k for k in BAD_KINDS if any(j["kind"] == k for j in jobs))]
    cols = ("converged", "settled", "failed", "stopped", "refused", "lost")
    lines = [
        f"soak: {doc['rounds']} rounds, preset {doc['preset']}, seed {doc['seed']}, "
        f"{doc['wall_s']:.0f} s",
        f"{'kind':14s} {'n':>4s} "
        + " ".join(f"{c[:7]:>7s}" for c in cols)
        + f" {'FALSE':>5s} {'med it':>6s} {'med s':>6s}  worst true error when converged",
    ]
    for kind in kinds:
        rows = [j for j in jobs if j["kind"] == kind]
        if not rows:
            continue
        counts = [sum(j["outcome"] == c for j in rows) for c in cols]
        false = sum(j["verdict"] == "false-converged" for j in rows)
        its = [j["iterations"] for j in rows if j["iterations"] is not None]
        walls = [j["wall_s"] for j in rows if j["wall_s"] is not None]
        conv = [j["true_error_norm"] for j in rows if j["outcome"] == "converged"]
        worst = (
            f"{max(n['t_mm'] for n in conv) * 1000:8.1f} µm {max(n['r_deg'] for n in conv):7.3f}°"
            if conv
            else "-"
        )
        lines.append(
            f"{kind:14s} {len(rows):4d} "
            + " ".join(f"{c:7d}" for c in counts)
            + f" {false:5d} {_median(its):6.0f} {_median(walls):6.1f}  {worst}"
        )
    flagged = [j for j in jobs if j["verdict"] in ("lost", "false-converged")]
    for j in flagged[:30]:
        lines.append(f"  round {j['round']:3d} job {j['job_id']} {j['verdict']}: {j['why']}")
    if len(flagged) > 30:
        lines.append(f"  … and {len(flagged) - 30} more")
    m = doc["rss_mb"]
    lines.append(
        f"memory: RSS {m['start']:.0f} MB at start, {m['after_warmup']:.0f} MB after "
        f"{doc['warmup_rounds']} warm-up rounds, {m['end']:.0f} MB at the end (peak "
        f"{m['peak']:.0f} MB): {doc['rss_growth_mb']:+.1f} MB, "
        f"{doc['rss_slope_mb_per_100_jobs']:+.1f} MB per 100 jobs "
        f"({'flat' if doc['memory_flat'] else 'GROWING'}; bound {doc['max_rss_growth_mb']:g} MB)"
    )
    lines.append(
        f"verdict: {'OK' if doc['ok'] else 'FAILED'} — {doc['lost']} lost, "
        f"{doc['false_converged']} falsely converged, {doc['refused']} refused"
    )
    return "\n".join(lines)


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def write_json(path: str | Path, doc: dict[str, Any]) -> None:
    from server.core.files import atomic_write_bytes

    atomic_write_bytes(Path(path), json.dumps(doc, indent=1).encode(), overwrite=True)
