"""Why a put-back read beyond the robot's reach gets no hand remedy, or which: the reading a
person would re-mount the sample by must be one to trust (a cover's reflection blanks the
sample, the scan sees too little of the reference, the reading turns it over, or it reads a
tilt on a surface that does not match the reference's)."""

from __future__ import annotations

import numpy as np

from server.estimation.estimator import PoseEstimate
from server.estimation.quality import CHANGED_MIN_MATCHED
from server.estimation.verify import VerifyParams
from server.servo.cover_tilt import CoverTilt
from server.servo.reach import Replacement

__all__ = [
    "HAND_MIN_SEEN",
    "MAX_HAND_TILT_DEG",
    "RESEAT_MIN_MATCHED",
    "blanked_reach_words",
    "flipped_reach_words",
    "unmatched_tilt_words",
    "unseen_reach_words",
]

#: The least share of the reference a scan must see again for its pose to say how to put the
#: sample back by hand (``unseen_reach_words``): what a verdict needs of a scan.
HAND_MIN_SEEN = VerifyParams().verdict_coverage


def blanked_reach_words(tilt: CoverTilt, hand: Replacement) -> str:
    """A put-back read beyond the robot's reach from a scan whose sample a cover's reflection
    blanks: what is left to see of it gives no pose to re-mount it by (the fly put back 7°
    off under a coverslip read as turned over, 175°, and a person turned it so), so the
    cover first, and the reach is checked again on the next run's first scan."""
    return (
        f"{tilt.why}, so the pose this scan read (beyond the robot's reach: its correction "
        f"would leave {hand.why}) is not one to re-mount the sample by: {tilt.words()}"
    )


def unseen_reach_words(estimate: PoseEstimate, hand: Replacement) -> str | None:
    """Why a put-back read beyond the robot's reach gets no hand remedy: its scan saw less
    of the reference again than a verdict needs (``VerifyParams.verdict_coverage``), so its
    pose is no turn to ask of a person (a dim session's fly, 7° off, read "tilted 178°", and
    a person turned it over); None: it saw enough, or there is no match to tell (``pca``)."""
    seen = estimate.quality.matched_reference_fraction
    if seen is None or seen >= HAND_MIN_SEEN:
        return None
    return (
        f"the first scan sees only {100 * seen:.0f} % of the reference's surface again "
        f"({estimate.quality.n_points} points), too little to say how to put the sample back "
        f"by hand: the pose it read is beyond the robot's reach ({_turn_words(hand)}), which a "
        "wrong reading would say too. Check that the sample on the "
        "platform is this reference's, right side up, that nothing covers it and the scan "
        "shows it as clearly as the reference's (the scanner's focus and light source), put it "
        "back near its reference pose by eye, and start again"
    )


#: A hand remedy that tilts the sample beyond this (deg) is no re-mount to ask by the
#: reading: a sample put back tilted that far lies upside down or is another one (an outside
#: tester's case: an ant's reference with a fly put back read "tilted 152°", and a person was
#: asked to re-seat it). A turn on the en-face view is not judged so: a slab put back turned
#: 178° about the beam (the shapes set's) is turned back by hand and converges.
MAX_HAND_TILT_DEG = 90.0


def flipped_reach_words(hand: Replacement) -> str | None:
    """Why a put-back read beyond the robot's reach with a tilt over ``MAX_HAND_TILT_DEG``
    gets no hand remedy, but a check; None: a re-mount a hand may make."""
    if hand.kind != "replace_sample":
        return None
    if float(np.hypot(hand.rotation_deg[0], hand.rotation_deg[1])) <= MAX_HAND_TILT_DEG:
        return None
    return (
        f"the first scan reads the sample {_turn_words(hand)}, tilted "
        f"{float(np.hypot(hand.rotation_deg[0], hand.rotation_deg[1])):.0f}°, beyond the "
        "robot's reach: no re-mount to make by this reading. It may lie upside down or be "
        "another sample: check that it is this reference's and right side up, put it back "
        "near its reference pose by eye, and start again"
    )


#: A hand remedy that re-seats a tilted sample is asked only of a scan that finds at least this
#: share of the reference's surface again (``CHANGED_MIN_MATCHED``: what an unchanged sample
#: finds). A sample re-mounted tilted is still the reference's surface, found again whole:
#: the ant and fly truly tilted 24-28° from their references found 93-99 % of it on their
#: first scan (half preset; each converged after the one re-seat asked). One lying upside
#: down reads a tilt its surface does not bear out: the ant turned over read "tilted 28°"
#: finding 80 %, then "18°" finding 66 %, the branch turned over "tilted 16°" finding 81-82 %,
#: and a person was asked to re-seat them twice before the job failed.
RESEAT_MIN_MATCHED = CHANGED_MIN_MATCHED


def unmatched_tilt_words(estimate: PoseEstimate, hand: Replacement) -> str | None:
    """Why a put-back read beyond the robot's reach, whose remedy would re-seat a tilted
    sample, gets no hand remedy: its scan finds too little of the reference's surface again
    for the tilt to be the sample's (``RESEAT_MIN_MATCHED``); None: a remedy to give (no
    re-seat asked, or the surface matches), or no match to tell (``pca``)."""
    seen = estimate.quality.matched_reference_fraction
    if hand.kind != "replace_sample" or not hand.asks_to_reseat():
        return None
    if seen is None or seen >= RESEAT_MIN_MATCHED:
        return None
    tilt = float(np.hypot(hand.rotation_deg[0], hand.rotation_deg[1]))
    return (
        f"the first scan reads the sample tilted {tilt:.0f}° from its reference "
        f"({_turn_words(hand)}), beyond the robot's reach, but finds only {100 * seen:.0f} % of "
        "the reference's surface again, where a sample re-mounted tilted shows all of it: "
        "no re-seat to make by this reading. It may lie upside down, be another sample, or "
        "have changed: check that it is this reference's and right side up, put it back "
        "near its reference pose by eye, and start again"
    )


def _turn_words(hand: Replacement) -> str:
    """How far off the reading puts the sample, without the limit's own words (a console
    reads those as "home the robot", no remedy for a reading not to be trusted)."""
    turn = float(np.linalg.norm(hand.rotation_deg))
    shift = float(np.linalg.norm(hand.translation_mm))
    return f"{turn:.0f}° and {shift:.1f} mm off its reference"
