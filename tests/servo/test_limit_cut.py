"""A stall the robot's limits made (``servo.limit_cut``): its words name the limit and what was
left of the steps, never the estimate's floor, and it offers the ``replace_sample`` remedy that
re-places the sample nearer the centre of the robot's range; the demo's operator follows it.

The seventh session's turned domain run, test 10: a fly put back turned 29.9° about z, whose
first (coarse) look read the turn a little short, so that the reach check passed; the robot
then stood at its W travel of -30° with 0.07° still to go, every step cut to 0.7-0.8 %, and the
job ended ``settled`` "at the estimate's floor". Here the same, deterministically: the
kinematic rig's first look reads the turn 0.3° short, the put-back 30.1° off, so that the
whole correction ends 0.04-0.1° beyond the envelope's and the travel's 30°."""

from __future__ import annotations

import numpy as np
import pytest
from kits.kinematic import QUIET, TRIALS, PatternKinematicRig, make_loop
from scipy.spatial.transform import Rotation

from server.geometry.transforms import invert_T, rotation_from_theta_u
from server.servo.limit_cut import LimitCut
from server.servo.loop import ServoResult
from server.servo.reach import Replacement

TRIAL = TRIALS[4]


class FirstLookShort(PatternKinematicRig):
    """The kinematic rig whose first look reads the sample's turn about the scanner's z
    ``short_deg`` short of the truth (a coarse scan's error), its later looks the truth."""

    def __init__(self, initial_pose: list[float], *, short_deg: float) -> None:
        super().__init__(initial_pose, noise=QUIET)
        self.short_deg = short_deg

    def estimate(self, volume, **kw):  # type: ignore[no-untyped-def]
        est = super().estimate(volume, **kw)
        if len(self.scans) > 1:
            return est
        T = est.T_oct_sample.copy()
        turn = Rotation.from_euler("z", -self.short_deg, degrees=True).as_matrix()
        T[:3, :3] = turn @ T[:3, :3]
        return est.__class__(**{**est.__dict__, "T_oct_sample": T})


def _turned(extra_deg: float) -> list[float]:
    pose = list(TRIAL["reference_pose"])
    pose[5] += extra_deg
    return pose


def _run(rig: PatternKinematicRig) -> ServoResult:
    return make_loop(rig, TRIAL["reference_pose"], strategy="fast").run()


def _follow(rig: PatternKinematicRig, hand: Replacement) -> None:
    """The remedy followed exactly: the sample turned about its centre and shifted on its
    mount, in the scanner's frame (``Operator.replace`` without a hand's error)."""
    T = rig.true_T_oct_sample()
    moved = T.copy()
    moved[:3, :3] = rotation_from_theta_u(np.deg2rad(hand.rotation_deg)) @ T[:3, :3]
    moved[:3, 3] = T[:3, 3] + hand.translation_mm
    T_oct_platform = rig.T_oct_base @ rig.hexapod.true_T_base_platform()
    rig.T_platform_sample = invert_T(T_oct_platform) @ moved


def test_a_stall_the_limits_cut_says_so_and_offers_to_re_place_the_sample() -> None:
    rig = FirstLookShort(_turned(30.1), short_deg=0.3)
    result = _run(rig)
    assert result.iterations > 5, result.reason  # the reach check let it start
    assert abs(rig.hexapod.q()[5]) == pytest.approx(30.0, abs=0.01)  # at its W travel
    # Before: "settled", "back within ±0.14° and ±14 µm (…: the estimate's floor with pca+icp
    # on this sample) … the estimate at this pattern is noisier than the tolerance".
    assert result.state == "failed"  # never converged, nor settled on the floor's say-so
    words = result.reason
    assert words.startswith("the robot's limits cut "), words
    assert "% of the commanded" in words and "the next would leave" in words
    assert "the hexapod's workspace (W would be 30.0" in words
    assert "the safety envelope" in words
    assert "the robot's limits stopped it, not the estimate" in words
    assert "floor" not in words and "noisier than the tolerance" not in words
    assert "re-mount it by hand nearer the centre of the robot's range (turn the sample" in words
    hand = result.replacement
    assert isinstance(hand, Replacement) and hand.kind == "replace_sample"
    assert "W would be 30.0" in hand.why
    # Halfway back to the centre of W's range: the robot's 30° turn halved, about z.
    assert abs(hand.rotation_deg[2]) == pytest.approx(15.0, abs=1.0)
    assert float(np.hypot(*hand.rotation_deg[:2])) < 1.0 and not hand.asks_to_reseat()
    # The bound the words quote still holds the truth (the verdict is no claim of within).
    assert result.bound is not None
    true_r_deg = float(np.linalg.norm(_true_error(rig)[3:]))
    assert 0.05 < true_r_deg <= result.bound.bound_r_deg


def test_the_re_placed_sample_is_finished_nearer_the_centre_of_the_robots_range() -> None:
    rig = FirstLookShort(_turned(30.1), short_deg=0.3)
    hand = _run(rig).replacement
    assert hand is not None
    _follow(rig, hand)
    again = _run(rig)
    assert again.state == "converged", again.reason
    assert abs(rig.hexapod.q()[5]) == pytest.approx(15.0, abs=1.0)  # room both ways


def test_the_same_put_back_read_right_from_the_start_converges_by_the_robot() -> None:
    # The control: within reach (29.9°) and read right, no step is cut at the end.
    rig = FirstLookShort(_turned(29.9), short_deg=0.0)
    result = _run(rig)
    assert result.state == "converged" and result.replacement is None


def test_the_cut_in_words() -> None:
    cut = LimitCut(
        crossed="the hexapod's workspace (W would be -30.068 °)", left=(0.007, 0.008), steps=2
    )
    assert cut.words() == (
        "the robot's limits cut 2 of its last 2 steps to 0.8 % of the commanded in median "
        "(0.7-0.8 %): the next would leave the hexapod's workspace (W would be -30.068 °)"
    )


def _true_error(rig: PatternKinematicRig) -> np.ndarray:
    from server.geometry.transforms import pose_error, pose_to_T

    return pose_error(pose_to_T(TRIAL["reference_pose"]), rig.true_T_oct_sample())


def test_the_papers_strategy_ends_a_cut_run_in_the_same_words_at_its_last_iteration() -> None:
    # Its stall test judges no window of shortened steps: such a run ends at max_iterations.
    rig = FirstLookShort(_turned(30.1), short_deg=0.3)
    loop = make_loop(
        rig, TRIAL["reference_pose"], strategy="paper", lambda_t=3.0, lambda_r=0.52,
        max_iterations=40,
    )  # fmt: skip
    result = loop.run()
    assert result.state == "failed" and result.iterations == 40
    assert result.reason.startswith("the robot's limits cut "), result.reason
    assert "(not converged after 40 iterations)" in result.reason
    hand = result.replacement
    assert hand is not None and abs(hand.rotation_deg[2]) == pytest.approx(15.0, abs=1.0)


def test_no_step_left_offers_the_same_re_placement_not_the_last_hundredths() -> None:
    # Read 0.8° short at first, 30.6° off: the steps end at W's travel with none left.
    rig = FirstLookShort(_turned(30.6), short_deg=0.8)
    result = _run(rig)
    assert result.state == "failed" and result.reason.startswith("the next step would leave")
    assert "nearer the centre of the robot's range (turn the sample about 15°" in result.reason
    hand = result.replacement
    assert hand is not None and hand.kind == "replace_sample"
    _follow(rig, hand)
    assert _run(rig).state == "converged"
    assert abs(rig.hexapod.q()[5]) == pytest.approx(15.0, abs=1.0)
