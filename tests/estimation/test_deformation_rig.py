"""The deformation reading on the simulator's samples (issue 23), each put back (changed)
at its reference pose at ``rig`` realism, half preset: the deformed ones read deformed, the
eroded and the unchanged ones do not (measured: deformed branch 4.4 µm, fly 2.3; eroded fly
1.0; unchanged 0.0-0.2)."""

from __future__ import annotations

import pytest

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.estimation.quality import deformed
from server.servo.observe import acquire


@pytest.mark.parametrize(
    ("builtin", "test", "expected"),
    [("changed", 5, True), ("changed", 10, True), ("changed", 11, False), ("paper", 4, False)],
)
def test_a_deformed_sample_reads_deformed_and_no_other(
    builtin: str, test: int, expected: bool
) -> None:
    trial = next(t for t in load_trials(builtin=builtin) if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig")
    setup.rig.place_sample_at_pose(trial.reference())  # the put-back sample, changed
    scan = acquire(
        scanner=setup.rig.scanner,
        hexapod=setup.rig.hexapod,
        T_oct_base_estimate=setup.rig.calibration,
    )
    estimate = setup.reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
    q = estimate.quality
    assert q.deformation_um is not None
    assert deformed(q) is expected, q.deformation_um
    assert q.changed or not expected
