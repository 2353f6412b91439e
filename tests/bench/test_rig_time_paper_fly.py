"""Issue 27's rig time at the loop's structure: the paper's fly (test 5, 21.7° and 3.2 mm
off) at the full grid takes the capped 5° steps its turn needs and no window more: a whole
step within the rig's largest step is followed by a window, and the first window's dead-beat
step starts the verdict's series (``step_credit``); the verdict still comes from a window
that carries a full scan's evidence, truly within tolerance."""

from __future__ import annotations

import math

import pytest

import server.servo.loop as loop
from server.bench.demo import load_trials, run_trial

pytestmark = pytest.mark.slow


def test_the_paper_fly_at_the_full_grid_takes_two_windows_not_three(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The sixth session's code took 6 coarse looks and 3 windows (5.14 s with the compute
    charged at 0.1 s an estimate): a third window after the first read 1.2 tolerances off.
    Now 6 and 2 (4.72 s), truly within 5 µm / 0.05°; the four 5° moves the turn needs stay (the
    hexapod's 10°/s is not touched)."""
    # The rig clock's compute charge fixed: the trajectory does not follow this machine's load.
    monkeypatch.setattr(loop, "compute_s", lambda timings: 0.1)
    trial = next(t for t in load_trials(builtin="paper") if t.test == 5)
    r = run_trial(trial, method="pca+icp", preset="full", realism="rig", strategy="fast")
    assert r.state == "converged", r.reason
    assert r.acquisitions is not None
    counts = {kind: int(a["count"]) for kind, a in r.acquisitions.items()}
    assert counts == {"coarse": 6, "window": 2}, counts
    e = r.final_true_error
    assert math.hypot(*e[:3]) <= 0.005 and math.hypot(*e[3:]) <= 0.05, e
    assert r.rig_time_breakdown_s is not None
    assert r.rig_time_breakdown_s["move"] >= 2.0  # 21.7° at 10°/s: the travel stays
    assert r.rig_time_s <= 4.9, r.rig_time_s  # 4.72 s here
