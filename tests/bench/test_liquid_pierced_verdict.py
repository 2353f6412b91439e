"""The fly piercing a liquid tilted 0.5° (artefacts test 7, half preset, fast strategy): the
liquid hid 22 % of its reference's surface, and its estimates met 5 µm / 0.05° three scans
in a row while truly 0.18° off about z (a FALSE converged, its bound ±0.15° broken). A
cover that hides part of the reference leaves the rotation defined only to
``HIDDEN_UNDEFINED_DEG``: the job ends ``settled`` with a bound that carries it, never
``converged`` beyond what it can vouch for."""

from __future__ import annotations

import math

import pytest

from server.bench.demo import run_trial
from server.bench.trials import load_trials

pytestmark = pytest.mark.slow  # one rig run at the half preset: ~40-90 s


def test_the_fly_piercing_a_tilted_liquid_ends_with_a_bound_that_holds() -> None:
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == 7)
    r = run_trial(trial, preset="half", realism="rig", strategy="fast", method="pca+icp")
    err = r.final_true_error
    t_um = 1000.0 * math.sqrt(sum(x * x for x in err[:3]))
    r_deg = math.sqrt(sum(x * x for x in err[3:]))
    assert not r.false_converged, (r.state, t_um, r_deg, r.reason)
    # Nothing of the fly changed: what the liquid hides is said as the liquid's (``covered``).
    assert "the sample changed since its reference" not in r.reason, r.reason
    # The liquid hid part of it: its rotation defined only to ~0.2°, whatever the tolerance.
    assert r.state != "converged" or r_deg <= 0.05, (r.state, r_deg, r.reason)
    if r.state == "settled":
        assert r.bound_holds, (t_um, r_deg, r.bound95_t_um, r.bound95_r_deg, r.reason)
        assert "defined only to ±0.20°" in r.reason
