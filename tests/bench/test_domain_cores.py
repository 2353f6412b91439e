"""The domain run's cores (issue 24's Show: "your cores: every put-back within 10 µm / 0.1°,
a core's roll reported undetermined with a bound that holds"): a standing and a lying core
of the seed-2 random put-backs, half grid, fast, ``rig`` with the rig's calibration error.
Their bounds once carried each scan's held roll as per-axis std (main at 75e5cdf: both
ended ``settled``, ±0.25° and ±0.36°, truly 0.06° and 0.04° off); with the whole
covariance through the hold they vouch for a converged verdict that the truth keeps."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import run_trial
from server.bench.putbacks import random_putback_trials
from server.devices.sim.rig import CalibrationError

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("test", [8, 15])  # a standing core, a lying core
def test_a_core_put_back_converges_within_a_bound_its_truth_keeps(test: int) -> None:
    trial = random_putback_trials(test, seed=2)[test - 1]
    assert "core" in trial.sample
    r = run_trial(
        trial,
        method="pca+icp",
        preset="half",
        realism="rig",
        strategy="fast",
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
    )
    assert r.state == "converged", r.reason
    e = np.asarray(r.true_determined_error)
    assert np.linalg.norm(e[:3]) <= 0.010 and np.linalg.norm(e[3:]) <= 0.1, (e, r.reason)
    assert r.bound95_r_deg is not None and r.bound95_t_um is not None
    assert (
        np.linalg.norm(e[3:]) <= r.bound95_r_deg and 1000 * np.linalg.norm(e[:3]) <= r.bound95_t_um
    )
    assert r.undetermined and all(u["holds"] for u in r.undetermined), r.undetermined
