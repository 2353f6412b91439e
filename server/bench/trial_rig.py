"""A trial's simulated rig (``octservo demo``'s and the tests'): the reference C-scan taken
with the sample's frame at the trial's ``reference_pose`` in one scanner session, the sample
(changed, where the trial says how) put back at its ``initial_pose`` in the next, with the
trial's artefacts; and the servo loop that repositions it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from server.bench.site_result import reference_site, trial_site
from server.bench.trials import Trial, trial_sample
from server.devices.interfaces import OctScanner
from server.devices.sim.realism import Realism, SessionLevels
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation.segmentation import SegmentationParams
from server.servo.loop import Method, ServoLoop, ServoParams
from server.servo.observe import acquire
from server.servo.session import build_reference

__all__ = ["TrialRig", "trial_rig"]


@dataclasses.dataclass(frozen=True)
class TrialRig:
    """A trial's simulated rig: its reference taken at the trial's reference pose, the sample
    (changed, if the trial says so) put back at its initial pose."""

    rig: SimulatedRig
    reference: Any
    """The loop's target (``session.Reference``)."""
    T_ref_true: Any
    """The sample's true pose when the reference was taken (4x4)."""
    reference_session: SessionLevels | None
    """The scanner's levels when the reference was taken (``rig`` realism; the follow-up's
    are ``rig.scanner.session``)."""
    site: Any = None
    """The trial's marked site's material at the reference (``site_truth.SiteMaterial``)."""
    site_region: Any = None
    """The estimator's view of that site (``estimation.site.SiteRegion``)."""

    def loop(
        self, params: ServoParams, *, clock: Any = None, scanner: OctScanner | None = None
    ) -> ServoLoop:
        """The servo loop that repositions it (``clock``: the loop's, default the rig's;
        ``scanner``: one in place of the rig's, say a test double wrapping it)."""
        return ServoLoop(
            scanner=self.rig.scanner if scanner is None else scanner,
            hexapod=self.rig.hexapod,
            T_oct_base_estimate=self.rig.calibration,
            reference=self.reference,
            params=params,
            clock=clock,
        )


def trial_rig(
    trial: Trial,
    *,
    method: Method = "pca+icp",
    preset: str = "half",
    calibration_error: CalibrationError = CalibrationError(1.0, 0.2, seed=7),
    seed: int = 0,
    base_dir: Path | None = None,
    realism: Realism = "ideal",
    params: SegmentationParams | None = None,
    site_weighting: bool = True,
) -> TrialRig:
    """A fresh simulated rig set up for ``trial`` (seeded by ``seed`` and the trial's number):
    the reference taken in one scanner session, the sample put back in the next;
    ``params``: the sample type's segmentation (default ``SegmentationParams()``);
    ``site_weighting``: weight the registration to the trial's site, if it has one."""
    ref_name, rep_name = trial.samples()
    ref_model = trial_sample(ref_name, base_dir)
    rig = SimulatedRig(
        preset=preset,
        sample=ref_model,
        seed=seed + 1000 * trial.test,
        calibration_error=calibration_error,
        realism=realism,
    )
    rig.place_sample_at_pose(trial.reference())
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    T_ref_true = rig.true_T_oct_sample()
    region = trial_site(trial, weighted=site_weighting)
    reference = build_reference(
        scan.volume,
        method=method,
        params=SegmentationParams() if params is None else params,
        platform_plane_hint=scan.hint,
        site=region,
    )
    repositioned = (
        trial_sample(rep_name, base_dir, reference=ref_model) if rep_name != ref_name else None
    )
    # The follow-up is another day's session: its own levels, noise and drift (at ``rig``).
    reference_session = rig.scanner.session
    rig.new_session()
    rig.place_sample_at_pose(trial.initial_pose, sample=repositioned, change=trial.change)
    if trial.artefacts is not None:  # the put-back session's situation (the reference: none)
        if realism != "rig" and not trial.artefacts.empty:
            raise ValueError(
                f"trial {trial.test}: its artefacts need --realism rig (the ideal scanner has none)"
            )
        rig.set_artefacts(trial.artefacts)
    return TrialRig(
        rig=rig,
        reference=reference,
        T_ref_true=T_ref_true,
        reference_session=reference_session,
        site=reference_site(trial, ref_model, T_ref_true),
        site_region=region,
    )
