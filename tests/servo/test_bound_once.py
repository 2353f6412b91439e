"""A job's end makes its bound once (``ending.run_bound``): the verdict and the result ask
for the same one, and ``pca``'s registers its cloud on the reference's (10-60 ms) to make
it; the result carries the bound the verdict weighed."""

from __future__ import annotations

import pytest
from kits.kinematic import QUIET, TRIALS, PatternKinematicRig, make_loop

import server.servo.ending as ending
from server.servo.loop import JobState

TRIAL = TRIALS[0]


@pytest.mark.parametrize("strategy", ["paper", "fast"])
def test_the_end_bound_is_made_once(monkeypatch, strategy) -> None:
    made = []
    real = ending.records_bound

    def counted(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(ending, "records_bound", counted)
    rig = PatternKinematicRig(TRIAL["initial_pose"], noise=QUIET)
    result = make_loop(
        rig, TRIAL["reference_pose"], method="pca", strategy=strategy, max_iterations=100
    ).run()
    assert result.state == JobState.CONVERGED, result.reason
    assert len(made) == 1, len(made)
    assert result.bound is made[0]
