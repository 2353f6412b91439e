"""A ``converged`` verdict must be vouched for by the job's own 95 % bound (issue 21, point 3;
issue 23, point 2), whatever the method: where the bound lies beyond
``CONVERGED_BOUND_TOLERANCES`` tolerances the loop takes up to ``EXTRA_SCANS`` more scans at
rest, and if the bound still lies beyond, the job ends ``settled`` with it, not converged."""

from __future__ import annotations

import numpy as np
from kits.kinematic import QUIET, TRIALS, PatternKinematicRig, make_loop

from server.servo.bound import EndBound
from server.servo.loop import JobState, ServoParams
from server.servo.settle import CONVERGED_BOUND_TOLERANCES, EXTRA_SCANS, end_verdict, vouches

TRIAL = TRIALS[0]
TOL = (0.005, 0.05)  # pca+icp's tolerances (mm, deg)


def _bound(*, t_mm: float, r_deg: float, n: int = 4) -> EndBound:
    return EndBound(
        estimate=np.zeros(6),
        bound_t_mm=t_mm,
        bound_r_deg=r_deg,
        radius_t_mm=t_mm,
        radius_r_deg=r_deg,
        n_scans=n,
    )


def test_the_vibrating_branch_is_not_converged_on_a_bound_of_0_29_degrees() -> None:
    # The soak's branch under 0.95 µm of vibration at 28.6 Hz: its scans met the tolerance,
    # its own bound said ±0.29°, and it was truly 0.171° off (a FALSE converged).
    wide = _bound(t_mm=0.004, r_deg=0.29)
    ended = end_verdict("converged", "2 scans within", bound=wide, tol=TOL, method="pca+icp")
    state, why = ended.state, ended.why
    assert state != JobState.CONVERGED
    assert state == JobState.SETTLED and "±0.29°" in why and "beyond 3x" in why
    # A bound within 3x the tolerance vouches for it; so does one at exactly 3x.
    for r_deg in (0.1, CONVERGED_BOUND_TOLERANCES * TOL[1]):
        narrow = _bound(t_mm=0.004, r_deg=r_deg)
        assert vouches(narrow, tol=TOL)
        ended = end_verdict("converged", "within", bound=narrow, tol=TOL, method="pca+icp")
        state, _ = ended.state, ended.why
        assert state == JobState.CONVERGED
    # The translation counts as much as the rotation.
    assert not vouches(_bound(t_mm=0.016, r_deg=0.01), tol=TOL)


class UnsureRig(PatternKinematicRig):
    """The quiet rig whose estimator states its own per-scan std (mm x3, deg x3)."""

    def __init__(self, initial_pose, *, std: np.ndarray) -> None:
        super().__init__(initial_pose, noise=QUIET)
        self.std = std

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        q = est.quality.__class__(**{**est.quality.__dict__, "pose_std": self.std})
        return est.__class__(**{**est.__dict__, "quality": q})


def _run(std: np.ndarray):
    rig = UnsureRig(TRIAL["initial_pose"], std=std)
    return make_loop(rig, TRIAL["reference_pose"], method="pca+icp", max_iterations=100).run()


def test_a_converged_its_bound_cannot_vouch_for_scans_again_at_rest_then_ends_settled() -> None:
    sure = _run(np.array([0.0002] * 3 + [0.002] * 3))
    assert sure.state == JobState.CONVERGED, sure.reason
    # The same run (the same noise draws), but an estimator that says each scan is ±0.04°:
    # its estimates meet the tolerance at the same scan, its bound cannot vouch for them.
    unsure = _run(np.array([0.0002] * 3 + [0.04] * 3))
    assert unsure.state == JobState.SETTLED, unsure.reason
    assert "its own 95 % bound lies beyond 3x it" in unsure.reason
    tol_r_deg = ServoParams(method="pca+icp").tolerances()[1]
    assert unsure.bound is not None and unsure.bound.bound_r_deg > 3 * tol_r_deg
    assert len(unsure.records) == len(sure.records) + EXTRA_SCANS
    # The scans it took beyond the verdict were at rest: no step after them.
    assert all(r.step_scale == 0.0 for r in unsure.records[-EXTRA_SCANS - 1 :])
