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
from server.estimation.observability import MIN_ROLL_RATIO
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


PLAIN = random_putback_trials(115, seed=1)


@pytest.mark.parametrize(("test", "free"), [(115, False), (6, True), (7, True), (8, True)])
def test_a_weak_roll_is_free_only_on_a_surface_of_revolution(test: int, free: bool) -> None:
    """The domain run's (seed 1, half grid) ant 115 read a roll ratio of 0.0040, under
    ``MIN_ROLL_RATIO``: held free on the code before, its truth 4° off, it ended a FALSE
    converged. Its reference turned about that axis does not lie on itself (growth 2.7), so
    its roll is told like any other DoF; the round slab 6's turn, the lying core 7's and the
    standing core 8's roll stay free."""
    trial = PLAIN[test - 1]
    setup = trial_rig(trial, method="pca+icp", preset="half", realism="rig")
    obs = setup.reference.estimator.observability()
    assert obs is not None
    rolls = [dof for dof in obs.free if dof.rotation]
    assert len(rolls) == (1 if free else 0), [(d.words(), d.ratio) for d in obs.free]
    if not free:  # the weak roll is still there, read by its ratio alone it would be free
        assert obs.ratios[0] < MIN_ROLL_RATIO
