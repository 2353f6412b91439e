"""A small site on a coarse grid (issue 23's sites Show at the half preset): the deformed
fly's 0.25 mm site holds ~120 of the half preset's 40 µm A-scans. Put back 10-30 µm off along
y (on the simulator, at ``rig`` realism), the estimate weighted to the site must still say
where the site is: with a kernel of one radius it slid 7-17 µm along the site's ridge (the
demo's trial then ended 8.3 µm off the site against a floor of 2.6); the kernel's σ of at
least 10 pitches (``SiteParams.min_sigma_pitches``) keeps it to a few µm."""

from __future__ import annotations

import numpy as np

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.transforms import apply_T, invert_T
from server.servo.loop import platform_plane_hint


def test_a_small_sites_estimate_on_the_half_grid_stays_on_it() -> None:
    trial = next(t for t in load_trials(builtin="sites") if t.test == 2)
    assert trial.site is not None and trial.site.radius_mm == 0.25
    setup = trial_rig(trial, preset="half", realism="rig", method="pca+icp")
    rig, reference = setup.rig, setup.reference
    X = setup.site.points_ref_mm  # the site's material at the reference (oct frame)
    errors_um = []
    for dy_um in (10.0, 20.0, 30.0):
        pose = np.asarray(trial.reference(), dtype=np.float64)
        pose[1] += dy_um / 1000.0
        rig.place_sample_at_pose(list(pose))
        moved = rig.true_T_oct_sample() @ invert_T(setup.T_ref_true)
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        e = reference.estimator.estimate(
            rig.scanner.acquire(),
            platform_plane_hint=hint,
            previous_T_oct_sample=moved @ reference.T_oct_sample,
        )
        seen = e.T_oct_sample @ invert_T(reference.T_oct_sample)
        d = apply_T(seen, X) - apply_T(moved, X)
        errors_um.append(1000.0 * float(np.sqrt(np.mean((d**2).sum(axis=1)))))
    # Measured: 7.2, 16.4, 10.5 µm with σ = one radius (rms 12.1); 2.9, 5.0, 6.4 now (5.0).
    rms = float(np.sqrt(np.mean(np.square(errors_um))))
    assert rms < 8.0, errors_um
