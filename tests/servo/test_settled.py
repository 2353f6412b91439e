"""The ``settled`` end (issue 23, point 2), through the loop on the kinematic rig: an estimate
that scatters around the truth above the tolerance ends ``settled`` with a 95 % bound that
holds for the truth; a series that drifts, jumps or still decreases never does; every ended
job reports its bound."""

from __future__ import annotations

import numpy as np
import pytest
from kits.kinematic import TRIALS, PatternKinematicRig, make_loop

from server.geometry.transforms import T_to_pose, pose_error, pose_to_T
from server.servo.loop import JobState

TRIAL = TRIALS[0]
#: Per-axis estimate noise (mm, deg) above pca's tolerances (20 µm, 0.3°) in norm.
NOISY = {"full": (0.012, 0.35), "full/4": (0.012, 0.35)}


class DriftingRig(PatternKinematicRig):
    """The noisy rig whose estimate is off by ``offset(scan)`` (mm x3, deg x3) at each scan:
    the sample creeping on its mount as the estimator sees it, or a jump between solutions."""

    def __init__(self, initial_pose, *, offset, seed: int) -> None:
        super().__init__(initial_pose, noise=NOISY)
        self.rng = np.random.default_rng(seed)
        self.offset = offset

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        pose = T_to_pose(est.T_oct_sample) + self.offset(len(self.scans))
        return est.__class__(**{**est.__dict__, "T_oct_sample": pose_to_T(pose)})


def _run(rig: PatternKinematicRig, **kw):
    kw.setdefault("max_iterations", 200)
    result = make_loop(rig, TRIAL["reference_pose"], method="pca", **kw).run()
    truth = pose_error(pose_to_T(TRIAL["reference_pose"]), rig.true_T_oct_sample())
    return result, 1000 * np.linalg.norm(truth[:3]), np.linalg.norm(truth[3:])


def test_an_estimate_scattering_above_tolerance_ends_settled_within_a_bound_that_holds() -> None:
    ends = []
    for seed in range(10):
        rig = PatternKinematicRig(TRIAL["initial_pose"], noise=NOISY)
        rig.rng = np.random.default_rng(seed)
        result, t_um, r_deg = _run(rig)
        ends.append(result.state)
        if result.state != JobState.SETTLED:
            continue
        b = result.bound
        assert b is not None
        assert t_um <= 1000 * b.bound_t_mm and r_deg <= b.bound_r_deg, (seed, t_um, r_deg, b)
        assert f"back within ±{b.bound_r_deg:.2f}° and ±{1000 * b.bound_t_mm:.0f} µm" in (
            result.reason
        )
        assert "pca+icp would" in result.reason  # the better method, named
        # Within 10 tolerances (20 µm, 0.3°): a bound a person can use.
        assert b.bound_t_mm <= 0.2 and b.bound_r_deg <= 3.0
    # The gate may refuse a noisy start (a jump of 3 estimates in a row): the rest settle.
    assert ends.count(JobState.SETTLED) >= 8, ends


def _creep(scan: int) -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 0.3 * scan])  # 0.3° a scan about z


def _jumps(scan: int) -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 1.5 if (scan // 5) % 2 else -1.5])  # between two solutions


@pytest.mark.parametrize("offset", [_creep, _jumps], ids=["drifting", "jumping"])
def test_a_drifting_or_jumping_series_never_ends_settled(offset) -> None:
    stalls = 0
    for seed in range(6):
        rig = DriftingRig(TRIAL["initial_pose"], offset=offset, seed=seed)
        result, _, _ = _run(rig)
        assert result.state == JobState.FAILED, (seed, result.reason)
        if "stopped decreasing" in result.reason:  # a stall: its bound's words say why not
            stalls += 1
            assert result.bound is not None  # an ended job says how close it was
            assert "still changing" in result.reason or "beyond 10x" in result.reason, result.reason
    assert stalls >= 4  # (the gate may refuse a noisy start: no stall to judge)


def test_a_still_decreasing_error_never_ends_settled() -> None:
    # Slow gains (λΔt = 0.05): the error still decreases when the iterations run out.
    rig = PatternKinematicRig(TRIAL["initial_pose"], noise=NOISY)
    result, t_um, r_deg = _run(
        rig, lambda_t=0.15, lambda_r=0.15, control_step_s=0.33, max_iterations=40
    )
    assert result.state == JobState.FAILED
    assert "not converged after 40 iterations" in result.reason
    b = result.bound  # said all the same, and it holds
    assert b is not None and t_um <= 1000 * b.bound_t_mm and r_deg <= b.bound_r_deg
