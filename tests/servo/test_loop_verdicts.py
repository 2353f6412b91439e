"""The loop's per-scan handling of estimates that do not match their reference (issue 21,
point 3), on the kinematic rig: an estimate that matched nothing is a failed scan (no move,
taken again, the job failed in words after a few in a row), never a pose; near the goal and
at the field of view's border near the reference a scan must match to be used. The match
figures themselves are the estimator's (``server.estimation.verify``): here a double sets them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from kits.kinematic import QUIET, TRIALS, KinematicRig, PatternKinematicRig, make_loop

from server.estimation.estimator import PoseEstimate
from server.servo import followup
from server.servo.loop import ServoLoop

TRIAL = TRIALS[2]
#: A cloud with depth (a random blob): no plane spanning the field to name.
BLOB = np.random.default_rng(0).normal(size=(5000, 3))


def _with(estimate: PoseEstimate, figures: dict) -> PoseEstimate:
    """``estimate`` with the quality (and points) the double's scan should carry (the figures
    a ``PoseQuality`` has: on a loop without the check, the same scans without them)."""
    known = {f.name for f in dataclasses.fields(estimate.quality)}
    q = dataclasses.replace(estimate.quality, **{k: v for k, v in figures.items() if k in known})
    out = dataclasses.replace(estimate, quality=q, points_mm=BLOB, T_oct_pca=np.eye(4))
    if not figures["matched"]:
        out = dataclasses.replace(out, T_oct_sample=np.full((4, 4), np.nan))
    return out


class FiguredRig(KinematicRig):
    """The kinematic rig whose estimates carry match figures: ``figures(i)`` for scan ``i``."""

    def __init__(self, initial_pose, figures) -> None:
        super().__init__(initial_pose)
        self.figures = figures
        self.scans = 0

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        self.scans += 1
        return _with(est, self.figures(self.scans - 1))


GOOD = {"match_share": 0.99, "reference_coverage": 0.95, "matched": True}
NOTHING = {"match_share": 0.0, "reference_coverage": 0.0, "matched": False}


def _loop(rig, **kw) -> ServoLoop:
    return make_loop(
        rig,
        TRIAL["reference_pose"],
        lambda_t=TRIAL["lambda_t"],
        lambda_r=TRIAL["lambda_r"],
        **kw,
    )


@pytest.mark.parametrize("strategy", ["paper", "fast"])
def test_an_estimate_that_matched_nothing_is_a_failed_scan_never_a_pose(strategy) -> None:
    rig = (FiguredRig if strategy == "paper" else FiguredPatternRig)(
        TRIAL["initial_pose"], lambda i: NOTHING
    )
    q0 = rig.hexapod.q().copy()
    result = _loop(rig, strategy=strategy).run()
    assert result.state == "failed"
    assert result.reason.startswith("3 scans in a row not used: the scan matched nothing")
    assert "Check that the sample on the platform is this reference's" in result.reason
    assert np.array_equal(rig.hexapod.q(), q0)  # no move on a pose it never had
    assert len(result.records) == 3
    assert all(r.failed_scan and r.rejected and r.step_scale == 0.0 for r in result.records)
    # The trace shows what the scan saw (the cloud's PCA frame), finite, never NaN.
    assert all(np.all(np.isfinite(r.T_oct_sample)) for r in result.records)


def test_one_unmatched_scan_among_good_ones_is_taken_again_and_the_run_converges() -> None:
    rig = FiguredRig(TRIAL["initial_pose"], lambda i: NOTHING if i in (2, 3) else GOOD)
    result = _loop(rig).run()
    assert result.state == "converged", result.reason
    assert [r.failed_scan for r in result.records[:5]] == [False, False, True, True, False]


@pytest.mark.parametrize("strategy", ["paper", "fast"])
def test_near_the_goal_a_scan_that_matches_too_little_earns_no_verdict(strategy) -> None:
    """The estimate reads the truth (within tolerance once there), but only half its points
    lie on the reference's surface: no verdict, the job fails in words."""
    poor = {"match_share": 0.5, "reference_coverage": 0.95, "matched": True}
    rig = (FiguredRig if strategy == "paper" else FiguredPatternRig)(
        TRIAL["initial_pose"], lambda i: poor
    )
    result = _loop(rig, strategy=strategy).run()
    assert result.state == "failed", result.reason
    assert "matches its reference too little for a verdict (50 % of its points" in result.reason
    assert not any(r.failed_scan for r in result.records[:2])  # far: the floor alone is asked


class FiguredPatternRig(PatternKinematicRig):
    """``PatternKinematicRig`` (scan patterns, the border beyond a distance) with figures."""

    def __init__(self, initial_pose, figures) -> None:
        super().__init__(initial_pose, noise=QUIET)
        self.figures = figures
        self.count = 0

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        self.count += 1
        return _with(est, self.figures(self.count - 1))


def test_the_border_check_is_not_skipped_near_the_reference_for_a_poor_match() -> None:
    """Fast: a cloud touching the field of view's border near the reference is used as it is
    (the reference's own may touch it) only when it matches: here 30 % of the reference is
    seen again. On main it converged."""
    poor = {"match_share": 0.99, "reference_coverage": 0.3, "matched": True}
    rig = FiguredPatternRig(TRIAL["initial_pose"], lambda i: poor)
    rig.border_beyond_mm = (np.asarray(TRIAL["reference_pose"][:3]), -1.0)  # always touching
    result = _loop(rig, strategy="fast").run()
    assert result.state == "failed", result.reason
    assert "touches the field of view's border near its reference" in result.reason
    assert "much of the sample is not seen" in result.reason


def test_a_good_match_at_the_border_near_the_reference_still_converges() -> None:
    rig = FiguredPatternRig(TRIAL["initial_pose"], lambda i: GOOD)
    rig.border_beyond_mm = (np.asarray(TRIAL["reference_pose"][:3]), -1.0)
    result = _loop(rig, strategy="fast").run()
    assert result.state == "converged", result.reason


def test_a_follow_up_scan_that_matched_nothing_is_no_converged_job(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The follow-up C-scan at the reached pose is stored as a biopsy with its pose: one that
    matched nothing has none, so the job is not reported converged on it."""
    state = {"follow_up": False}
    rig = FiguredRig(TRIAL["initial_pose"], lambda i: NOTHING if state["follow_up"] else GOOD)
    loop = make_loop(rig, TRIAL["reference_pose"])
    loop.params = dataclasses.replace(loop.params, acquire_followup=True)
    observe = followup.observe

    def follow_up(**kw):  # type: ignore[no-untyped-def]
        state["follow_up"] = True
        return observe(**kw)

    monkeypatch.setattr(followup, "observe", follow_up)
    result = loop.run()
    assert state["follow_up"] and result.state == "failed" and loop.state == "failed"
    assert result.reason.startswith("the follow-up scan: the scan matched nothing")
