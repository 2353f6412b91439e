"""The artefact soak's seed 5, test 14 (``octservo demo --random-artefacts 200 --seed 5 --preset
half --strategy fast``): the branch under a coverslip, which the operator tilts to 8° as the
first run's remedy says (its faces then reflect past the scanner). The coarse and full scans
read the platform and took the glass's 78 µm off; the windows read none and took nothing off,
and the job servoed to them: failed, truly 39-77 µm off, in words that blamed the estimate's
noise. A window that reads no platform in such a run is not used, and the run takes full
scans: the job ends truly as close as it says, or fails in the glass's words."""

from __future__ import annotations

import math

import pytest

from server.bench.artefact_soak import random_artefact_trials
from server.bench.demo import run_trial

pytestmark = pytest.mark.slow  # one rig trial at the half preset (two runs): ~10-40 s


def test_the_branch_under_a_coverslip_tilted_past_the_scanner_ends_truthfully() -> None:
    trial = random_artefact_trials(14, seed=5)[13]
    assert trial.artefacts is not None and trial.artefacts.cover is not None
    r = run_trial(trial, preset="half", realism="rig", strategy="fast", method="pca+icp")
    err = r.final_true_error
    t_um = 1000.0 * math.sqrt(sum(x * x for x in err[:3]))
    r_deg = math.sqrt(sum(x * x for x in err[3:]))
    assert not r.false_converged, (r.state, t_um, r_deg, r.reason)
    if r.state == "failed":
        assert "coverslip" in r.reason or "glass" in r.reason, r.reason
    else:  # converged or settled: truly as close as it says
        assert t_um <= 15.0 and r_deg <= 0.15, (r.state, t_um, r_deg, r.reason)
        if r.bound95_t_um is not None:
            assert r.bound_holds, (t_um, r_deg, r.bound95_t_um, r.bound95_r_deg)
