"""The built-in set of changes combined (issue 24, point 3): ``octservo demo --trials
combined`` reads it, and it holds what the issue asks for."""

from __future__ import annotations

from server.bench.trials import load_trials
from server.data import TRIAL_SETS
from server.devices.sim.changes import apply_changes
from server.devices.sim.samples import PAPER_SAMPLE_NAMES, procedural_sample


def _kinds(trial_change: list) -> set[str]:  # type: ignore[type-arg]
    kinds = set()
    for c in trial_change:
        if c.kind == "scale":
            pct = c.spec.pct
            kinds.add("flatten" if pct[2] < 0 and pct[0] == pct[1] == 0 else "one-axis")
        else:
            kinds.add(c.kind)
    return kinds


def test_the_combined_set_is_built_in_and_holds_every_combination() -> None:
    assert TRIAL_SETS["combined"] == "combined.json"
    trials = load_trials(builtin="combined")
    assert len(trials) >= 8
    assert len({t.test for t in trials}) == len(trials)
    combos = [_kinds(t.change or []) for t in trials]
    assert all(len(k) >= 2 for k in combos), combos  # every trial combines changes
    for wanted in (
        {"cut", "shrink"},
        {"cut", "shrink", "flatten"},
        {"one-axis", "erode"},
        {"cut", "flatten", "erode"},
    ):
        assert wanted in combos, wanted
    samples = {t.sample for t in trials}
    assert len(samples) >= 3 and samples - set(PAPER_SAMPLE_NAMES), samples
    # A changed sample's tolerance (changed.json's), never the unchanged one's.
    assert all((t.tol_t_mm, t.tol_r_deg) == (0.01, 0.1) for t in trials)


def test_each_combined_change_applies_to_its_sample() -> None:
    for trial in load_trials(builtin="combined"):
        changed = apply_changes(procedural_sample(trial.sample), trial.change)
        assert changed.change is not None
        assert len(changed.change.changes) == len(trial.change or [])
