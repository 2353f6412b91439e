"""One scene three rig-time suites share: TABLE II's trial 6 (the fly, 18° off about z) on a
simulated rig, its reference taken at the reference pose, the sample then put back at the
trial's initial pose; and the loop over it with the trial's gains."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from server.bench.demo import load_trials
from server.bench.trials import Trial
from server.devices.sim.rig import SimulatedRig
from server.estimation.segmentation import SegmentationParams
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
