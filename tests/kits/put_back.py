"""One scene three rig-time suites share: TABLE II's trial 6 (the fly, 18° off about z) on a
simulated rig, its reference taken at the reference pose, the sample then put back at the
trial's initial pose; and the loop over it with the trial's gains."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from server.bench.demo import TrialRig, load_trials, trial_rig
from server.bench.trials import Trial
from server.devices.presets import PRESETS
from server.devices.sim.artefacts import Motion
from server.devices.sim.rig import SimulatedRig
from server.estimation.estimator import PoseEstimate
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import pose_error
from server.servo.loop import ServoLoop, ServoParams, platform_plane_hint
from server.servo.session import Reference, build_reference


@dataclass(frozen=True)
class PutBack:
    """The rig with the sample put back, and what the loop registers it on."""

    trial: Trial
    rig: SimulatedRig
    reference: Reference

    def loop(self, **params: Any) -> ServoLoop:
        """The loop over the rig, with the trial's gains and ``params``."""
        return ServoLoop(
            scanner=self.rig.scanner,
            hexapod=self.rig.hexapod,
            T_oct_base_estimate=self.rig.calibration,
            reference=self.reference,
            params=ServoParams(
                lambda_t=self.trial.lambda_t, lambda_r=self.trial.lambda_r, **params
            ),
        )


def fly_put_back(*, preset: str, clock: Any = None) -> PutBack:
    """Trial 6 put back on a ``preset`` rig (seed 6000); ``clock``: the rig's, set before
    the reference is taken (a recording clock sees every cost)."""
    trial = {t.test: t for t in load_trials()}[6]
    rig = SimulatedRig(preset=preset, sample="fly", seed=6000)
    if clock is not None:
        rig.clock = rig.scanner.clock = rig.hexapod.clock = clock
    rig.place_sample_at_pose(trial.reference())
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    reference = build_reference(
        rig.scanner.acquire(),
        method="pca+icp",
        params=SegmentationParams(),
        platform_plane_hint=hint,
    )
    rig.place_sample_at_pose(trial.initial_pose)
    return PutBack(trial=trial, rig=rig, reference=reference)


def still_rolls_deg(test: int, *, vibration_um: float, scans: int) -> list[float]:
    """Each still full scan's rotation off the reference pose (deg) at the artefacts set's
    trial ``test`` (its pose, its artefacts): the reference under the reference session's
    default vibration, the scans under ``vibration_um``."""
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == test)
    assert trial.artefacts is not None
    motion = (trial.artefacts.motion or Motion()).model_copy(update={"vibration_um": vibration_um})
    trial = trial.model_copy(
        update={"artefacts": trial.artefacts.model_copy(update={"motion": motion})}
    )
    setup = trial_rig(trial, preset="full", realism="rig")
    rig, estimator = setup.rig, setup.reference.estimator
    rig.place_sample_at_pose(list(trial.reference()))
    off = []
    for _ in range(scans):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(
            rig.scanner.acquire_pattern(PRESETS["full"]), platform_plane_hint=hint
        )
        assert est.quality.matched, est.quality
        err = pose_error(est.T_oct_sample, setup.reference.T_oct_sample)
        off.append(float(np.linalg.norm(err[3:])))
    return off


def loop_estimates(setup: TrialRig, *, scans: int, preset: str = "half") -> list[PoseEstimate]:
    """``scans`` scans of the sample where it lies, each estimated as the loop does: from the
    last estimate, with the platform's plane predicted from the hexapod's pose; every one
    matched."""
    rig, estimator = setup.rig, setup.reference.estimator
    prev = None
    out = []
    for _ in range(scans):
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        est = estimator.estimate(
            rig.scanner.acquire_pattern(PRESETS[preset]),
            platform_plane_hint=hint,
            previous_T_oct_sample=prev,
        )
        assert est.quality.matched, est.quality
        out.append(est)
        prev = est.T_oct_sample
    return out
