"""The soak benchmark's rules: the plan of rounds, what a round records, and the verdict on
it from those facts alone (no app, no network: ``server.bench.soak`` runs the rounds)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from server.bench.live import TERMINAL, Followed
from server.bench.trial_result import FALSE_SUCCESS_FACTOR

#: Deliberately bad requests, by name (issue 8's cases); each is chosen in turn.
BAD_KINDS: dict[str, dict[str, Any]] = {
    # The paper's law: the fast strategy steps dead-beat whatever the gains (the API's default).
    "oscillating": {
        "strategy": "paper", "method": "pca", "lambda_t": 1.5, "lambda_r": 1.5,
        "control_step_s": 1.3, "k_diverging": 100, "max_iterations": 1000,
    },
    "limit-cycle": {
        "strategy": "paper", "lambda_t": 0.033, "lambda_r": 0.033, "control_step_s": 60,
    },
    "tiny-tolerance": {"tol_t_mm": 0.0001, "tol_r_deg": 0.001, "max_iterations": 8},
    "pca": {"method": "pca"},
    "unstable": {"lambda_t": 3.0, "lambda_r": 0.52, "control_step_s": 0.7},  # λΔt = 2.1
}  # fmt: skip
Verdict = Literal["ok", "refused", "lost", "false-converged"]


@dataclasses.dataclass
class SoakRow:
    """One round: what was asked, what the API said, what the simulator knows."""

    round: int
    kind: str
    """``default`` or a ``BAD_KINDS`` name."""
    body: dict[str, Any]
    http_status: int | None = None
    job_id: int | None = None
    state: str | None = None
    """The stored state (``GET /jobs/{id}``) once the events ended."""
    event_state: str | None = None
    """The state the terminal ``state`` event carried (None: no terminal event)."""
    event_iterations: int = 0
    """Distinct ``iteration`` events received."""
    reason: str | None = None
    iterations: int | None = None
    tol_t_mm: float | None = None
    tol_r_deg: float | None = None
    feature_error: list[float] | None = None
    true_error: list[float] | None = None
    """Reference TRUE pose − reached TRUE pose (mm x3, deg x3)."""
    initial_true_error: list[float] | None = None
    placement: list[float] | None = None
    placement_tries: int = 0
    fault_before: str | None = None
    """A hexapod fault left by the round before, cleared through the API."""
    mismatch: str | None = None
    """Why the stored job disagrees with its events, or why it did not end."""
    wall_s: float | None = None
    """From the request to the terminal event."""
    job_s: float | None = None
    """The job's own ``ended_at − started_at``."""
    rss_mb: float | None = None
    verdict: Verdict | None = None
    why: str = ""

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["feature_error_norm"] = error_norms(self.feature_error)
        out["true_error_norm"] = error_norms(self.true_error)
        out["outcome"] = outcome(self)
        return out


def error_norms(e: Sequence[float] | None) -> dict[str, float] | None:
    if e is None:
        return None
    v = np.asarray(e, dtype=np.float64)
    return {"t_mm": float(np.linalg.norm(v[:3])), "r_deg": float(np.linalg.norm(v[3:]))}


def classify(row: SoakRow, *, factor: float = FALSE_SUCCESS_FACTOR) -> tuple[Verdict, str]:
    """The verdict on one round, from its recorded facts alone."""
    if row.http_status == 422 and row.kind != "default":
        return "refused", row.reason or "parameters refused"
    if row.http_status == 422:
        return "lost", f"the paper's defaults were refused: {row.reason}"
    if row.http_status != 202:
        return "lost", f"the request answered {row.http_status}: {row.reason}"
    if row.mismatch is not None:
        return "lost", row.mismatch
    if row.state not in TERMINAL:
        return "lost", f"the job is still {row.state!r}"
    if row.event_state != row.state:
        return "lost", f"the events said {row.event_state!r}, the store says {row.state!r}"
    if row.state == "converged":
        n = error_norms(row.true_error)
        if n is None or row.tol_t_mm is None or row.tol_r_deg is None:
            return "lost", "converged, but its true error or tolerances are unknown"
        if n["t_mm"] > factor * row.tol_t_mm or n["r_deg"] > factor * row.tol_r_deg:
            return "false-converged", (
                f"converged {n['t_mm'] * 1000:.1f} µm / {n['r_deg']:.3f}° from the true "
                f"reference; {factor:g}x its tolerance is {factor * row.tol_t_mm * 1000:.1f} µm"
                f" / {factor * row.tol_r_deg:.3f}°"
            )
    return "ok", ""


def outcome(row: SoakRow) -> str:
    """The round's bucket in ``outcomes``: ``refused``, ``lost`` or the job's final state."""
    if row.verdict in ("refused", "lost"):
        return row.verdict
    return row.state or "lost"


@dataclasses.dataclass(frozen=True)
class RoundPlan:
    round: int
    kind: str
    body: dict[str, Any]


def plan_rounds(
    *, rounds: int, seed: int, bad_fraction: float, bad_kinds: Sequence[str] = tuple(BAD_KINDS)
) -> list[RoundPlan]:
    """``round(bad_fraction x rounds)`` seeded rounds get bad parameters, the kinds in turn."""
    rng = np.random.default_rng([seed, 1])
    n_bad = min(rounds, round(bad_fraction * rounds)) if bad_kinds else 0
    bad = sorted(rng.choice(rounds, size=n_bad, replace=False).tolist()) if n_bad else []
    kinds = {r: bad_kinds[i % len(bad_kinds)] for i, r in enumerate(bad)}
    return [
        RoundPlan(r, kinds.get(r, "default"), dict(BAD_KINDS.get(kinds.get(r, ""), {})))
        for r in range(rounds)
    ]


def event_store_mismatch(followed: Followed, job: dict[str, Any], timeout_s: float) -> str | None:
    """Why the stored job and its events disagree (or why it did not end); None if they
    agree."""
    ev = followed.terminal
    if ev is None:
        why = followed.problem or f"no terminal state within {timeout_s:.0f} s"
        return f"{why} (stored: {job['state']}, {len(followed.iterations)} iteration events)"
    if job["state"] not in TERMINAL:
        return f"the events ended {ev['state']!r} but the store still says {job['state']!r}"
    for key in ("state", "iteration", "reason"):
        if ev.get(key) != job.get(key):
            return f"{key}: the events said {ev.get(key)!r}, the store says {job.get(key)!r}"
    if followed.iterations != set(range(job["iteration"])):
        return f"{len(followed.iterations)} iteration events for {job['iteration']} iterations"
    return None
