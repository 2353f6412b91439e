"""Whether the robot can correct a put-back at all, and what a person should do when it cannot.

A sample put back turned 30° about z, or far off, asks the hexapod for a motion its travel or
the rig's safety envelope does not allow; the loop used to step toward it until the next step
would leave them, then end with a remedy no one could act on. Here the whole correction
(the motion that takes the sample from where the first scan saw it to its reference pose, in
one unsaturated step through the hand-eye estimate) is checked against the same limits
``MoveLimiter`` applies (``correction_blocked``: where it ends), before any motion: beyond
them the job ends at once with a ``Replacement``: the turn and the shift a person gives the
sample on its mount, in the scanner's frame and in words ("turn it about 31° clockwise on
the en-face view and move it 1.2 mm along +x"), after which the robot does the rest; or,
where the same motion fits from the home pose, "home the robot" (``home_robot``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np

from server.geometry.transforms import FloatArray

__all__ = ["NOTHING_WORDS", "RemedyKind", "Replacement", "replacement_words"]

#: What a person does: put the sample back by hand (its correction is beyond the envelope or
#: the travel from anywhere), or home the robot (it stands too near a limit for it).
RemedyKind = Literal["replace_sample", "home_robot"]

#: Components smaller than these are not worth asking a hand for (the robot does them).
_HAND_DEG = 1.0
_HAND_MM = 0.1
#: A tilt the robot can correct is left to it; a hand only re-seats a sample tilted more.
_HAND_TILT_DEG = 5.0
#: The words of a re-placement that asks no component of a hand.
NOTHING_WORDS = "put the sample back as it was when the reference was taken"


@dataclasses.dataclass(frozen=True)
class Replacement:
    """What a person should do to the sample by hand so that the robot can do the rest."""

    rotation_deg: FloatArray
    """The turn the sample needs about its own centre, θu in the scanner (``oct``) frame
    (deg): +z is clockwise on the en-face view (x right, y down, z into the sample)."""
    translation_mm: FloatArray
    """The shift its centre needs, in the scanner frame (mm)."""
    why: str
    """What the robot cannot do (the limit its correction would cross), in words."""
    kind: RemedyKind = "replace_sample"
    """What the remedy is: the sample put back by hand, or the robot homed first."""

    @classmethod
    def from_error(
        cls, error: FloatArray, *, why: str, kind: RemedyKind = "replace_sample"
    ) -> Replacement:
        """From a pose error with the paper's sign, reference − current (mm x3, deg x3): the
        correction the sample needs."""
        e = np.asarray(error, dtype=np.float64)
        return cls(rotation_deg=e[3:].copy(), translation_mm=e[:3].copy(), why=why, kind=kind)

    def asks_to_reseat(self) -> bool:
        """Whether the words ask to re-seat a tilted sample (else only a turn and a shift)."""
        return float(np.hypot(self.rotation_deg[0], self.rotation_deg[1])) >= _HAND_TILT_DEG

    def asks_nothing(self) -> bool:
        """Whether no component is worth a hand (each under what a hand can do)."""
        return self.kind == "replace_sample" and self.words() == NOTHING_WORDS

    def reason(self) -> str:
        """The job's end in words: what the robot cannot do, and what a person does."""
        if self.kind == "home_robot":
            return (
                f"the correction would leave {self.why} from where the robot stands: home the "
                "robot (the sample moves with the platform), put the sample back if it left "
                "the field of view, then start again: from home it is within reach"
            )
        return (
            "the robot cannot bring the sample to its reference pose from here (its correction "
            f"would leave {self.why}): re-mount it by hand ({self.words()}), then start again"
        )

    def words(self) -> str:
        """The person's instruction, one sentence."""
        if self.kind == "home_robot":
            return "home the robot, then start again"
        return replacement_words(self.rotation_deg, self.translation_mm)

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "rotation_deg": [round(float(v), 3) for v in self.rotation_deg],
            "translation_mm": [round(float(v), 4) for v in self.translation_mm],
            "why": self.why,
            "words": self.words(),
        }


def replacement_words(rotation_deg: FloatArray, translation_mm: FloatArray) -> str:
    """ "turn the sample about 31° clockwise on the en-face view and move it 1.2 mm along +x
    and 0.4 mm along −y"; a tilt a hand must fix is named apart (re-seat it flat)."""
    r = np.asarray(rotation_deg, dtype=np.float64)
    t = np.asarray(translation_mm, dtype=np.float64)
    parts: list[str] = []
    if abs(r[2]) >= _HAND_DEG:
        sense = "clockwise" if r[2] > 0 else "counter-clockwise"
        parts.append(f"turn the sample about {abs(r[2]):.0f}° {sense} on the en-face view")
    shifts = [
        f"{abs(v):.1f} mm along {'+' if v > 0 else '−'}{axis}"
        for axis, v in zip("xy", t[:2], strict=True)
        if abs(v) >= _HAND_MM
    ]
    if shifts:
        verb = "move it" if parts else "move the sample"
        parts.append(f"{verb} {' and '.join(shifts)} (the en-face view's axes)")
    tilt = float(np.hypot(r[0], r[1]))
    if tilt >= _HAND_TILT_DEG:
        parts.append(f"re-seat it flat on its mount (it is tilted {tilt:.0f}° from its reference)")
    if abs(t[2]) >= 10 * _HAND_MM:
        parts.append(f"its height differs by {abs(t[2]):.1f} mm: check the mount")
    if not parts:
        return NOTHING_WORDS
    return ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1]
