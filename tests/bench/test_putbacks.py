"""The domain run's draws and summary (``demo --random-putbacks``, issue 24's Show): references
in the central field, put-backs uniform within the stated reach (or turned 25-35° about z),
every shape as often, and a summary that counts a trial within bound only as its rule says."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.bench.domain import domain_summary, failure_group, format_domain, within_bound
from server.bench.putbacks import DOMAIN_SHAPES, TURNED, random_putback_trials


def _relative(reference: Any, initial: Any) -> tuple[float, float, float, float]:
    """(shift mm, depth mm, tilt deg, turn about z deg) of a put-back from its reference."""
    ref, ini = np.asarray(reference), np.asarray(initial)
    R = Rotation.from_rotvec(np.deg2rad(ini[3:])) * Rotation.from_rotvec(np.deg2rad(ref[3:])).inv()
    z = R.apply([0.0, 0.0, 1.0])
    tilt = math.degrees(math.acos(min(1.0, z[2])))
    # The twist about z: the turn left once the tilt (about a horizontal axis) is undone.
    swing = Rotation.align_vectors([z], [[0.0, 0.0, 1.0]])[0]
    turn = math.degrees((swing.inv() * R).as_rotvec()[2])
    shift = ini[:3] - ref[:3]
    return float(np.linalg.norm(shift)), float(abs(shift[2])), tilt, turn


def test_put_backs_lie_within_reach_and_in_the_field() -> None:
    trials = random_putback_trials(16, seed=5)
    assert [t.test for t in trials] == list(range(1, 17))
    assert random_putback_trials(16, seed=5) == trials  # the seed says which
    assert random_putback_trials(2, seed=6) != trials[:2]
    counts = {s: sum(t.sample == s for t in trials) for s in DOMAIN_SHAPES}
    assert set(counts.values()) == {2}, counts  # each shape as often
    turns = []
    for t in trials:
        ref = np.asarray(t.reference())
        assert np.all(ref[:3] >= [3.0, 3.5, 0.5]) and np.all(ref[:3] <= [5.0, 5.5, 1.2]), ref
        shift, depth, tilt, turn = _relative(t.reference(), t.initial_pose)
        assert shift <= 3.0 + 1e-3 and depth <= 0.3 + 1e-3, (t.test, shift, depth)
        assert tilt <= 10.0 + 1e-2 and abs(turn) <= 25.0 + 1e-2, (t.test, tilt, turn)
        turns.append(turn)
    assert min(turns) < -10 and max(turns) > 10  # both senses drawn


def test_turned_put_backs_are_turned_25_to_35_degrees_either_way() -> None:
    trials = random_putback_trials(16, seed=2, shapes=["fly", "slab"], reach=TURNED)
    assert {t.sample for t in trials} == {"fly", "slab"}
    turns = [_relative(t.reference(), t.initial_pose)[3] for t in trials]
    assert all(25.0 - 1e-2 <= abs(a) <= 35.0 + 1e-2 for a in turns), turns
    assert min(turns) < 0 < max(turns)


def test_an_unknown_shape_is_refused_in_words() -> None:
    with pytest.raises(
        ValueError, match=r"--shapes takes names among branch, fly, ant, .*not degraded-fly"
    ):
        random_putback_trials(2, shapes=["fly", "degraded-fly"])


def _trial(test: int, sample: str, state: str, t_um: float, r_deg: float, **kw: Any) -> dict:
    e = [t_um / 1000.0, 0.0, 0.0, r_deg, 0.0, 0.0]
    return {
        "test": test,
        "sample": sample,
        "state": state,
        "reason": kw.pop("reason", "done"),
        "final_true_error": kw.pop("final", e),
        "true_determined_error": kw.pop("determined", None),
        "undetermined": kw.pop("undetermined", None),
        "false_converged": kw.pop("false_converged", False),
        "hand_replacements": kw.pop("hands", 0),
        "rig_time_s": kw.pop("rig_s", 10.0),
    }


def test_the_summary_counts_a_trial_within_bound_only_as_its_rule_says() -> None:
    far = [0.05, 0.0, 0.0, 20.0, 0.0, 0.0]  # the core's roll left free: 20° off, 50 µm
    trials = [
        _trial(1, "fly", "converged", 4.0, 0.05, rig_s=8.0),
        _trial(2, "fly", "converged", 12.0, 0.05),  # beyond 10 µm: not within
        _trial(3, "fly", "failed", 1.0, 0.01, reason="8 scans without 2 in a row within 5 µm"),
        _trial(
            4,
            "core",
            "converged",
            0,
            0,
            final=far,
            determined=[0.003, 0, 0, 0.04, 0, 0],
            undetermined=[{"dof": "roll", "bound": 30.0, "true": 20.0, "holds": True}],
            hands=1,
        ),
        _trial(
            5,
            "core",
            "converged",
            0,
            0,
            final=far,
            determined=[0.003, 0, 0, 0.04, 0, 0],
            undetermined=[{"dof": "roll", "bound": 10.0, "true": 20.0, "holds": False}],
            false_converged=True,
        ),
        _trial(6, "fly", "failed", 300.0, 3.0, reason="9 scans without 2 in a row within 5 µm"),
    ]
    assert [within_bound(t) for t in trials] == [True, False, False, True, False, False]
    s = domain_summary(trials)
    assert s["all"]["within_bound"] == 2 and s["all"]["truly_within_at_end"] == 3
    assert s["shapes"]["core"]["within_bound"] == 1 and s["shapes"]["core"]["false_converged"] == 1
    assert s["shapes"]["core"]["hand_replacements"] == {"0": 1, "1": 1}
    assert s["shapes"]["fly"]["median_rig_time_s"] == 10.0
    # A converged trial beyond the domain's bound names that bound, not the 95 % bound it held.
    assert failure_group(trials[1]).endswith("beyond the domain's 10 µm / 0.1°")
    # The two "without 2 in a row" failures differ in their numbers only: one group.
    (group,) = [g for w, g in s["failures"].items() if w.startswith("failed: # scans")]
    assert group["count"] == 2 and group["tests"] == [3, 6] and group["shapes"] == {"fly": 2}
    assert sum(g["count"] for g in s["failures"].values()) == 4
    text = format_domain(s)
    assert "2 x failed: # scans without # in a row within # µm [fly 2; tests 3,6]" in text
    assert "FALSE converged" in text


def test_the_demo_runs_random_put_backs_and_prints_their_summary(tmp_path, capsys) -> None:
    from server.cli import main

    out = tmp_path / "domain.json"
    argv = ["demo", "--random-putbacks", "1", "--seed", "3", "--shapes", "slab"]
    argv += ["--strategy", "fast", "--realism", "ideal", "--json", str(out)]
    main(argv)
    doc = json.loads(out.read_text())
    (trial,) = doc["trials"]
    assert trial["sample"] == "slab" and "hand_replacements" in trial and trial["rig_time_s"] > 0
    assert doc["domain"]["all"]["trials"] == 1
    assert doc["domain"]["all"]["within_bound"] == int(within_bound(trial))
    printed = capsys.readouterr().out
    assert "== domain run: method pca+icp, strategy fast ==" in printed
    assert "slab              1" in printed


def test_the_demo_refuses_shapes_without_random_put_backs(capsys) -> None:
    from server.cli import main

    assert main(["demo", "--shapes", "slab"]) == 2
    assert "--shapes and --turned go with --random-putbacks N" in capsys.readouterr().err
