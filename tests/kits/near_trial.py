"""The servo tests' common run: the paper's first trial's reference and a near put-back
(0.5 mm and ~7° off, within the robot's reach), at ``rig`` realism on the half grid, the fast
strategy with ``pca+icp`` and no follow-up; the sample, a swapped one, the put-back's
artefacts and the seed are each test's own."""

from __future__ import annotations

from typing import Any

from server.bench.trial_rig import TrialRig, trial_rig
from server.bench.trials import Trial
from server.servo.loop import ServoParams, ServoResult

__all__ = ["NEAR_INITIAL", "NEAR_REFERENCE", "near_trial", "run_near"]

NEAR_REFERENCE = [4.0, 4.5, 1.0, 0.0, 0.0, 5.0]
NEAR_INITIAL = [4.4, 4.2, 1.1, 2.0, -1.0, 12.0]


def near_trial(
    *,
    sample: str,
    repositioned_sample: str | None = None,
    artefacts: dict[str, Any] | None = None,
) -> Trial:
    """The trial: ``sample``'s reference at ``NEAR_REFERENCE``, put back at ``NEAR_INITIAL``
    (``repositioned_sample`` instead where given), with ``artefacts`` in the put-back."""
    return Trial(
        test=1,
        sample=sample,
        repositioned_sample=repositioned_sample,
        lambda_t=3,
        lambda_r=0.52,
        reference_pose=NEAR_REFERENCE,
        initial_pose=NEAR_INITIAL,
        artefacts=artefacts,
    )


def run_near(trial: Trial, *, seed: int = 0) -> tuple[TrialRig, ServoResult]:
    """``trial`` run to its end on a fresh rig: the rig (its truth) and the result."""
    setup = trial_rig(trial, preset="half", realism="rig", seed=seed)
    params = ServoParams(
        lambda_t=trial.lambda_t,
        lambda_r=trial.lambda_r,
        strategy="fast",
        method="pca+icp",
        acquire_followup=False,
    )
    return setup, setup.loop(params).run()
