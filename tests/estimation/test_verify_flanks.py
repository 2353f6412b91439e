"""A core's flanks that its reference did not see (issue 24's domain run): a reference taken in
a dimmer session loses its steepest sides, a brighter put-back sees them, and those points
matched nothing: a clean scan at the truth read 85 % (the lying core) and 89 % (the standing
one) on the reference's surface, under the 90 % a verdict needs, and the job failed "matches
its reference too little". Points that continue a reference flank outward and down are left
out of the share; another sample's are not."""

from __future__ import annotations

import pytest

from server.bench.demo import trial_rig
from server.bench.trials import Trial
from server.devices.sim.samples import procedural_sample
from server.estimation.verify import VerifyParams, match_figures
from server.geometry.transforms import invert_T
from server.servo.observe import acquire

#: The domain run's (seed 1) tests 7 and 24: their references' sessions 5.3 and 4.3 dB dimmer
#: (signal over the floor) than their put-backs'.
CASES = [
    (7, "core", (4.3372, 4.1999, 0.9717, -0.1597, 0.3, 70.7226)),
    (24, "standing-core", (4.1463, 4.9617, 0.802, 2.3728, 2.2899, -43.3792)),
]


@pytest.mark.parametrize(("test", "sample", "reference"), CASES)
def test_a_flank_the_dim_reference_did_not_see_still_matches(
    test: int, sample: str, reference: tuple[float, ...]
) -> None:
    trial = Trial(
        test=test,
        sample=sample,
        lambda_t=3,
        lambda_r=0.52,
        reference_pose=reference,  # type: ignore[arg-type]
        initial_pose=reference,  # type: ignore[arg-type]  # put back where it was
    )
    setup = trial_rig(trial, method="pca+icp", preset="half", realism="rig")
    before, now = setup.reference_session, setup.rig.scanner.session
    assert before is not None
    snr = now.brightness_db - now.noise_floor_db - (before.brightness_db - before.noise_floor_db)
    assert snr > 4.0, (before, now)  # the case: a brighter put-back than its reference
    scan = acquire(
        scanner=setup.rig.scanner,
        hexapod=setup.rig.hexapod,
        T_oct_base_estimate=setup.rig.calibration,
    )
    estimator = setup.reference.estimator
    est = estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
    X = invert_T(setup.T_ref_true) @ setup.reference.T_oct_sample
    truth = setup.rig.true_T_oct_sample() @ X
    pitch_mm = max(scan.volume.voxel_size_um[:2]) / 1000.0
    fig = match_figures(
        estimator.reference, est.points_mm, T_oct_sample=truth, pitch_mm=pitch_mm, with_std=False
    )
    assert fig.match_share >= VerifyParams().verdict_share, fig
    # Another sample laid where this one was still matches little: the flanks' rule leaves
    # out only what continues the reference's own slopes.
    other = procedural_sample("fly").visible_points(truth, pitch_mm=pitch_mm)
    wrong = match_figures(
        estimator.reference,
        other,
        T_oct_sample=truth,
        pitch_mm=pitch_mm,
        with_std=False,
    )
    assert wrong.match_share < 0.6, wrong
