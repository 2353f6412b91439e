"""Changes combined (issue 24, point 3), at the product's defaults (half preset, ``rig``,
fast): the fly cut 20 %, shrunk 3 % and flattened 5 % is never ``converged`` beyond 3x its
tolerance of the truth (it was, 0.34° off: the whole body's rigid fit turns with its unseen
underside); it ends within its tolerance or settled with a bound the truth keeps."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import run_trial
from server.bench.trials import load_trials

pytestmark = pytest.mark.slow


def test_the_fly_cut_shrunk_and_flattened_is_no_false_converged() -> None:
    (trial,) = [t for t in load_trials(builtin="combined") if t.test == 2]
    r = run_trial(trial, method="pca+icp", preset="half", realism="rig", strategy="fast")
    assert not r.false_converged, r.reason
    e = np.asarray(r.final_true_error)
    if r.state == "converged":
        assert np.linalg.norm(e[3:]) <= 0.2, (e, r.reason)
    else:
        assert r.state == "settled", r.reason
        assert r.bound_holds, (e, r.bound95_r_deg, r.reason)
        assert "unevenly" in r.reason
