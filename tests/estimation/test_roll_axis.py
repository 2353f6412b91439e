"""A free roll's axis line found from the reference's shape laid on itself turned
(``estimation.roll_axis``; issue 24's domain run): the information matrix's eigenvector put
the standing core's axis 0.30-0.40° off its truth, and a core turned 26-28° about it and held
there about that axis converged 0.155° and 0.185° off (FALSE)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.putbacks import TURNED, random_putback_trials
from server.devices.sim.samples import _canonicalise, procedural_sample
from server.devices.sim.tissue_shapes import TISSUE_SHAPES
from server.geometry.transforms import invert_T

TRIALS = random_putback_trials(40, seed=1, reach=TURNED)


@pytest.mark.parametrize(("test", "within_deg"), [(8, 0.15), (32, 0.15), (40, 0.2), (7, 0.3)])
def test_a_free_rolls_axis_is_the_shapes_own(test: int, within_deg: float) -> None:
    """The turned domain run's (seed 1) standing cores 8, 32, 40 (on the code before 0.30°,
    0.40°, 0.31° off their true axis) and lying core 7 (1.41°): the free roll's axis, mapped
    to the scanner's frame at the reference, against the mesh's own axis there."""
    trial = TRIALS[test - 1]
    setup = trial_rig(trial, method="pca+icp", preset="half", realism="rig")
    obs = setup.reference.estimator.observability()
    assert obs is not None and len(obs.free) == 1 and obs.free[0].rotation
    G, _, _ = _canonicalise(TISSUE_SHAPES[trial.sample]())
    column = 2 if trial.sample == "standing-core" else 0  # the core's axis in its mesh
    T_oct_mesh = setup.T_ref_true @ invert_T(procedural_sample(trial.sample).T_mesh_sample)
    truth = T_oct_mesh[:3, :3] @ G[:3, column]
    truth /= np.linalg.norm(truth)
    found = setup.reference.T_oct_sample[:3, :3] @ obs.free[0].axis
    off_deg = np.degrees(np.arccos(min(1.0, abs(float(found @ truth)))))
    assert off_deg <= within_deg
