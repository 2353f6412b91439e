"""A still view's own shape read as a knock (issue 24's domain run): the ant put back 2.3 mm
off read "surface jumps of 54.6 µm between B-scans" on its first scan, and the same again,
B-scan for B-scan, on every rescan, until its job failed with the sample unmoved. Motion never
repeats itself: a rescan whose reading repeats the last rescan's is taken back."""

from __future__ import annotations

import numpy as np

from server.bench.demo import trial_rig
from server.bench.putbacks import random_putback_trials
from server.devices.presets import PRESETS, lateral_pattern
from server.estimation.artefacts import ScanMotion
from server.estimation.motion_fit import REPEAT_SHARE, repeated
from server.servo.loop import platform_plane_hint


def test_an_unmoved_views_knock_is_taken_back_on_its_rescan() -> None:
    """The domain run's (seed 1) trial 35 as its job began: the first coarse scan asks for a
    rescan, the rescan (nothing moved) reads the same and is used (on the code before: a
    rescan again, three times, and the job failed)."""
    trial = random_putback_trials(35, seed=1)[34]
    assert trial.sample == "ant"
    setup = trial_rig(trial, method="pca+icp", preset="half", realism="rig")
    rig, estimator = setup.rig, setup.reference.estimator
    pattern = lateral_pattern(PRESETS["half"], 2)
    rescans = []
    for _ in range(2):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(rig.scanner.acquire_pattern(pattern), platform_plane_hint=hint)
        assert est.artefacts is not None and est.artefacts.motion is not None
        assert est.artefacts.motion.max_jump_um > 40.0  # the reading at issue, each time
        rescans.append(est.artefacts.rescan)
    assert rescans == [True, False]


def test_a_reading_repeats_only_where_it_is_the_same() -> None:
    """Offsets correlated B-scan for B-scan repeat; a vibration's fresh ones do not; without
    offsets, the figures must agree within ``REPEAT_SHARE``."""
    rng = np.random.default_rng(0)
    shape = np.cumsum(rng.normal(size=225))
    knock = ScanMotion(6.1, 54.6, corrected=False, rescan=True)
    assert repeated(knock, shape + rng.normal(0, 0.1, 225), (knock, shape))
    assert not repeated(knock, rng.normal(size=225), (knock, rng.normal(size=225)))
    near = ScanMotion(6.1 * (1 + REPEAT_SHARE / 2), 54.6, corrected=False, rescan=True)
    far = ScanMotion(6.1, 54.6 * (1 + 3 * REPEAT_SHARE), corrected=False, rescan=True)
    assert repeated(near, None, (knock, None))
    assert not repeated(far, None, (knock, None))
