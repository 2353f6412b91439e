"""The servo loop's logic on a kinematic rig: an estimator that reads the ground truth, so
these tests isolate the loop (convergence, stop, faults, limits) from the imaging."""

from __future__ import annotations

import dataclasses
import re
import threading

import numpy as np
import pytest
from kits.kinematic import TRIALS, KinematicRig, make_loop

from server.devices.sim.rig import CalibrationError
from server.geometry.transforms import pose_error, pose_to_T
from server.servo.loop import ServoParams


@pytest.mark.parametrize(
    "trial", [TRIALS[2], TRIALS[5], TRIALS[9]], ids=lambda t: f"test{t['test']}"
)
def test_converges_from_table2_initial_error_with_calibration_error(trial) -> None:
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(
        rig, trial["reference_pose"], lambda_t=trial["lambda_t"], lambda_r=trial["lambda_r"]
    )
    result = loop.run()
    assert result.state == "converged", result.reason
    assert result.iterations <= 60
    true_error = pose_error(pose_to_T(trial["reference_pose"]), rig.true_T_oct_sample())
    # The truth-reading estimator leaves only the tolerance and the hexapod's repeatability.
    assert np.all(np.abs(true_error[:3]) < 0.003)
    assert np.all(np.abs(true_error[3:]) < 0.03)
    # The first iteration reports the trial's initial error with the paper's sign (its
    # rotation part is θu(R* Rᵀ), not the difference of two θu vectors, so only t compares).
    np.testing.assert_allclose(result.records[0].error[:3], trial["initial_error"][:3], atol=1e-6)


def test_stop_from_another_thread_halts_within_one_step() -> None:
    trial = TRIALS[2]
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(rig, trial["reference_pose"])
    q_at_stop: list[np.ndarray] = []

    def on_record(record) -> None:
        if record.iteration == 2:
            threading.Thread(target=loop.stop, args=("LIMS asked to stop",)).start()
            q_at_stop.append(rig.hexapod.q().copy())

    loop.subscribe(on_record)
    result = loop.run()
    assert result.state == "stopped"
    assert result.reason == "LIMS asked to stop"
    assert result.iterations <= 4
    # An orderly stop leaves the robot usable; nothing moved after the stop was seen.
    assert rig.hexapod.fault is None
    assert len(q_at_stop) == 1


def test_emergency_stop_leaves_hexapod_faulted() -> None:
    trial = TRIALS[0]
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(rig, trial["reference_pose"])
    loop.subscribe(lambda r: r.iteration == 1 and loop.stop("emergency stop", emergency=True))
    result = loop.run()
    assert result.state == "stopped"
    assert rig.hexapod.fault is not None


@pytest.mark.parametrize("emergency_first", [True, False])
def test_an_emergency_stops_words_stand_whatever_stop_follows(emergency_first: bool) -> None:
    """An e-stop then a job's stop 50 ms later ended 'stopped by admin#1': the emergency's
    reason was overwritten (an outside tester's case). The emergency's words stand, in
    either order; an orderly stop's own words stand against a later orderly one."""
    trial = TRIALS[0]
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(rig, trial["reference_pose"])

    def on_record(record) -> None:
        if record.iteration != 1:
            return
        if emergency_first:
            loop.stop("emergency stop by admin#1", emergency=True)
            loop.stop("stopped by admin#1")
        else:
            loop.stop("stopped by admin#1")
            loop.stop("stopped by lims#2")
            loop.stop("emergency stop by admin#1", emergency=True)

    loop.subscribe(on_record)
    result = loop.run()
    assert result.state == "stopped"
    assert result.reason == "emergency stop by admin#1"
    assert rig.hexapod.fault is not None


def test_the_first_orderly_stops_words_stand() -> None:
    trial = TRIALS[0]
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(rig, trial["reference_pose"])
    loop.subscribe(
        lambda r: (
            r.iteration == 1 and (loop.stop("stopped by admin#1"), loop.stop("stopped by lims#2"))
        )
    )
    result = loop.run()
    assert result.reason == "stopped by admin#1"
    assert rig.hexapod.fault is None


@pytest.mark.parametrize(
    ("setup", "reason"),
    [
        (lambda rig: setattr(rig, "n_points", 10), "too few points"),
        (lambda rig: setattr(rig, "touches_border", True), "border"),
        (lambda rig: setattr(rig, "fail_acquire_at", 3), "scanner timed out"),
    ],
)
def test_faults_stop_the_loop(setup, reason) -> None:
    trial = TRIALS[0]
    rig = KinematicRig(trial["initial_pose"])
    setup(rig)
    q0 = rig.hexapod.q().copy()
    result = make_loop(rig, trial["reference_pose"]).run()
    assert result.state == "failed"
    assert reason in result.reason
    if rig.fail_acquire_at is None:
        np.testing.assert_array_equal(rig.hexapod.q(), q0)  # it never moved on a bad estimate


def test_target_outside_workspace_fails_without_faulting_the_robot() -> None:
    # A reference 15 mm below the current pose: the hexapod's Z travel is ±6.35 mm.
    start = [4.0, 4.5, 1.0, 0.0, 0.0, 0.0]
    rig = KinematicRig(start)
    q_start = rig.hexapod.q()
    result = make_loop(rig, [4.0, 4.5, 16.0, 0.0, 0.0, 0.0], calib=CalibrationError()).run()
    assert result.state == "failed"
    assert "workspace" in result.reason and "safety envelope" in result.reason
    # Known at the first scan: no motion toward the limit, a remedy a person can follow.
    assert np.allclose(rig.hexapod.q(), q_start)
    assert result.replacement is not None and result.iterations == 1
    assert abs(result.replacement.translation_mm[2]) == pytest.approx(15.0, abs=0.05)
    # The axis beyond its travel in words and units, not an array of six numbers.
    assert re.search(r"Z would be -?\d+\.\d{3} mm \(limits -?[\d.]+ to [\d.]+ mm\)", result.reason)
    assert "q = [" not in result.reason, result.reason
    assert rig.hexapod.fault is None  # clipped by the controller, never refused by the robot
    assert rig.hexapod.limits.contains(rig.hexapod.q())


def test_unstable_control_step_is_refused() -> None:
    with pytest.raises(ValueError, match="unstable"):
        ServoParams(lambda_t=3.0, control_step_s=0.7).dt_s()


def test_an_orderly_stop_after_the_end_leaves_the_robot_alone_an_emergency_one_does_not() -> None:
    """The store writer's failure callback can stop a job whose loop has just ended: that
    must not leave a robot faulted that no loop will clear (it made the next job a 409)."""
    trial = TRIALS[2]
    rig = KinematicRig(trial["initial_pose"])
    loop = make_loop(rig, trial["reference_pose"], lambda_t=3.0, lambda_r=0.52)
    assert loop.run().state == "converged"
    loop.stop("the job's record could not be stored")
    assert rig.hexapod.fault is None
    loop.stop("emergency stop", emergency=True)
    assert rig.hexapod.fault is not None


def test_a_verdict_on_a_sample_flagged_changed_says_so() -> None:
    """Issue 9: a sample the estimate flags as changed (here: 16 % of the reference's surface
    not found again, a size read 3 % smaller) converges with the change in its reason; an
    unchanged one's reason has none of it."""
    from server.estimation.estimator import change_words

    class ChangedRig(KinematicRig):
        def estimate(self, volume, **kw):
            e = super().estimate(volume, **kw)
            q = dataclasses.replace(
                e.quality, changed=True, matched_reference_fraction=0.84, scale_change_pct=-3.1
            )
            return dataclasses.replace(e, quality=q)

    trial = TRIALS[2]
    for rig_type, flagged in ((KinematicRig, False), (ChangedRig, True)):
        rig = rig_type(trial["initial_pose"])
        result = make_loop(rig, trial["reference_pose"], strategy="fast").run()
        assert result.state == "converged", result.reason
        assert ("the sample changed since its reference" in result.reason) == flagged
    assert "16 % of the reference's surface is not found again" in result.reason
    assert "its size reads -3.1 %" in result.reason
    q = rig.estimate(rig.acquire()).quality
    assert change_words(dataclasses.replace(q, changed=False)) is None
