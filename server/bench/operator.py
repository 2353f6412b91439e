"""The demo's simulated operator: where a job ends because the sample lies beyond the robot's
reach, a person follows its remedy by hand (turns and shifts the sample on its mount), with a
hand's error, and the trial goes on (issue 24, point 2); where it ends because a cover's
reflection blanks the sample, they tilt the cover as its remedy says (issue 21)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from server.devices.sim.artefacts import MAX_TILT_DEG
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import FloatArray, rotation_from_theta_u
from server.servo.cover_tilt import CoverTilt
from server.servo.reach import Replacement

__all__ = ["Operator"]


@dataclasses.dataclass(frozen=True)
class Operator:
    """A person at the rig: how well and how often they put a sample back by hand."""

    hand_mm: float = 0.5
    """Error of a hand's shift, uniform within ± this per lateral axis (mm)."""
    hand_deg: float = 5.0
    """Error of a hand's turn about the vertical, uniform within ± this (deg)."""
    seconds: float = 30.0
    """Rig time one re-placement costs (the pathologist's wait)."""
    max_replacements: int = 2
    """A trial's re-placements at most; then its job's end stands."""
    hand_tilt_deg: float = 0.5
    """Error of a hand's tilt of a cover, uniform within ± this (deg): a shim's thickness
    (0.2 mm under a 22 mm coverslip's edge is 0.5°)."""
    max_cover_tilts: int = 2
    """A trial's cover tilts at most; then its job's end stands."""

    def replace(self, rig: SimulatedRig, remedy: Replacement, *, rng: np.random.Generator) -> None:
        """The sample turned and shifted on its mount as ``remedy`` says, with a hand's
        error, about its own centre in the scanner's frame; its height stays (it rests on
        the mount). The rig clock counts the person's time."""
        turn_deg = np.asarray(remedy.rotation_deg, dtype=np.float64).copy()
        if not remedy.asks_to_reseat():  # the words ask for a turn only: a hand turns it flat
            turn_deg[:2] = 0.0
        turn_deg[2] += rng.uniform(-self.hand_deg, self.hand_deg)
        shift_mm = np.asarray(remedy.translation_mm, dtype=np.float64).copy()
        shift_mm[:2] += rng.uniform(-self.hand_mm, self.hand_mm, size=2)
        shift_mm[2] = 0.0
        T = rig.true_T_oct_sample()
        if rig.realism == "rig":  # place_sample sets the pose without the drift so far
            T[:3, 3] -= rig.scanner.drift_mm()
        moved: FloatArray = T.copy()
        moved[:3, :3] = rotation_from_theta_u(np.deg2rad(turn_deg)) @ T[:3, :3]
        moved[:3, 3] = T[:3, 3] + shift_mm
        rig.place_sample(T_oct_sample=moved)
        rig.clock.advance(self.seconds, cause="idle")  # the rig waits for the person

    def tilt_cover(
        self, rig: SimulatedRig, remedy: CoverTilt, *, rng: np.random.Generator
    ) -> dict[str, Any] | None:
        """The rig's cover tilted by ``remedy.tilt_deg`` with a hand's error, either way
        (the simulator tilts a glass about the platform's y, a liquid's surface about the
        base's y: the rig under it tilted); what was done, for the trial's ``cover_tilts``
        (None: the rig has no cover to tilt). The rig clock counts the person's time."""
        cover = rig.artefacts.cover
        if cover is None:
            return None
        sign = 1.0 if rng.random() < 0.5 else -1.0
        hand_deg = rng.uniform(-self.hand_tilt_deg, self.hand_tilt_deg)
        if remedy.further_tilt_deg is not None:  # further against the platform, about its y
            aim_deg = float(cover.tilt_deg) + remedy.further_tilt_deg + hand_deg
        else:  # by so much against the beam, either way
            aim_deg = sign * (remedy.tilt_deg + hand_deg)
        to_deg = round(float(np.clip(aim_deg, -MAX_TILT_DEG, MAX_TILT_DEG)), 3)
        given = rig.artefacts.model_dump(mode="json", exclude_unset=True)
        given["cover"] = {**cover.model_dump(mode="json", exclude_unset=True), "tilt_deg": to_deg}
        rig.set_artefacts(given)  # the same cover, tilted (as given stays the trial's)
        rig.clock.advance(self.seconds, cause="idle")  # the rig waits for the person
        return {
            "cover": cover.kind,
            "seen": remedy.cover,
            "asked_tilt_deg": remedy.tilt_deg,
            "asked_further_tilt_deg": remedy.further_tilt_deg,
            "from_tilt_deg": float(cover.tilt_deg),
            "to_tilt_deg": to_deg,
            "seconds": self.seconds,
        }
