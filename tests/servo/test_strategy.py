"""The ``fast`` strategy (issue 11): coarse scans while far, dead-beat steps, a verdict only
from scans on the reference's pattern, a sample brought into view; and the simulator's scan
patterns it relies on."""

from __future__ import annotations

import numpy as np
import pytest
from kits.kinematic import COARSE, FULL, QUIET, TRIALS, PatternKinematicRig, make_loop

from server.devices.interfaces import PatternScanner, scan_patterns
from server.devices.presets import PRESETS, lateral_pattern
from server.devices.sim.oct_model import TELESTO_II
from server.devices.sim.rig import SimulatedRig
from server.geometry.transforms import pose_error, pose_to_T
from server.servo.strategy import FastParams, FastPlan

TOL = (0.002, 0.02)


def plan(*, tol_t_mm: float = TOL[0], **kw) -> FastPlan:
    return FastPlan(
        patterns=(FULL, lateral_pattern(FULL, 2), COARSE),
        reference_pattern=FULL,
        tol_t_mm=tol_t_mm,
        tol_r_deg=TOL[1],
        params=FastParams(**kw),
    )


# -- the plan, pure -------------------------------------------------------------------------
def test_plan_scans_coarse_while_far_then_the_reference_pattern() -> None:
    p = plan()
    assert p.pattern() == COARSE  # the coarsest within 85 µm: 100 x 112 A-scans, 80 µm
    assert p.update([1.0, 0, 0, 0, 0, 5.0], pattern=COARSE) == "running"
    assert p.pattern() == COARSE
    assert p.update([0.01, 0, 0, 0, 0, 0.1], pattern=COARSE) == "running"
    assert p.pattern() == FULL


def test_coarse_scans_never_earn_the_verdict() -> None:
    p = plan(coarse_t_mm=0.0, coarse_r_deg=0.0)  # never "near": always the coarse pattern
    for _ in range(20):
        assert p.update(np.zeros(6), pattern=COARSE) == "running"


def test_verdict_needs_consecutive_reference_scans_within_tolerance_without_holding() -> None:
    p = plan(n_verify=2)  # the default: no holding
    p.update([0.001, 0, 0, 0, 0, 0.01], pattern=COARSE)  # near: the reference's pattern next
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "running"
    assert p.update([0.003, 0, 0, 0, 0, 0.01], pattern=FULL) == "running"  # breaks the series
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "running"
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "converged"
    assert "2 consecutive scans" in p.why and "full" in p.why
    assert not p.hold


def test_held_scans_at_rest_give_the_verdict_by_their_mean() -> None:
    """Near the goal the platform holds still: two scans of one pose whose mean is within
    tolerance make the verdict though one alone is not (noise about a pose within it)."""
    p = plan(n_verify=2, max_held=3, hold_to_verify=True)
    p.update([0.001, 0, 0, 0, 0, 0.01], pattern=COARSE)
    assert p.update([0.0025, 0, 0, 0, 0, 0.03], pattern=FULL) == "running"  # 1.5 tol: held
    assert p.hold and p.held_mean_error() is None
    assert p.update([0.001, 0, 0, 0, 0, 0.005], pattern=FULL) == "converged"  # mean 0.0175°
    assert "mean of 2 scans" in p.why and "at rest" in p.why


def test_held_scans_that_miss_step_by_their_mean_and_far_ones_are_not_held() -> None:
    p = plan(n_verify=2, max_held=3, hold_to_verify=True)
    p.update([0.001, 0, 0, 0, 0, 0.01], pattern=COARSE)
    far = [0.0, 0, 0, 0, 0, 0.08]  # 4 tolerances: stepped by at once
    assert p.update(far, pattern=FULL, feature_error=far) == "running"
    assert not p.hold and p.held_mean_error() is None
    errors = ([0, 0, 0, 0, 0, 0.03], [0, 0, 0, 0, 0, 0.045], [0, 0, 0, 0, 0, 0.03])
    for k, e in enumerate(errors):  # each within 3x, their mean (0.035°) not within
        assert p.update(e, pattern=FULL, feature_error=np.asarray(e) * 2) == "running"
        assert p.hold == (k < 2)
    np.testing.assert_allclose(p.held_mean_error(), [0, 0, 0, 0, 0, 0.07])  # feature errors'
    # After the step: a new series (the scans before the move measured another pose).
    assert p.update([0, 0, 0, 0, 0, 0.025], pattern=FULL) == "running" and p.hold
    assert p.update([0, 0, 0, 0, 0, 0.01], pattern=FULL) == "converged"


def test_noise_above_tolerance_at_the_reference_pattern_fails_as_stalled() -> None:
    p = plan(max_verify=4, tol_t_mm=0.002)
    assert p.update([0.003, 0, 0, 0, 0, 0.0], pattern=COARSE) == "running"  # near: verify now
    assert p.pattern() == FULL
    states = [p.update([0.003, 0, 0, 0, 0, 0.0], pattern=FULL) for _ in range(4)]
    assert states == ["running"] * 3 + ["stalled"]
    assert "noisier than the tolerance" in p.why


def test_a_growing_error_fails_as_diverging_noise_does_not() -> None:
    p = plan(k_grow=3)
    states = [p.update([0.1 * 1.5**k, 0, 0, 0, 0, 0], pattern=COARSE) for k in range(4)]
    assert states == ["running"] * 3 + ["diverging"]
    p = plan(k_grow=3)  # three small rises in a row: noise, not a divergence
    states = [p.update([0.1 + 0.01 * k, 0, 0, 0, 0, 0], pattern=COARSE) for k in range(6)]
    assert "diverging" not in states


def test_untrusted_estimates_take_the_requests_gains_and_changed_samples_a_damped_step() -> None:
    p = plan(min_fitness=0.8)
    assert p.step_fraction(icp_fitness=0.95, changed=False) == 1.0
    assert p.step_fraction(icp_fitness=0.5, changed=False) is None
    assert p.step_fraction(icp_fitness=0.95, changed=True) == 0.5
    assert p.step_fraction(icp_fitness=0.5, changed=True) is None


def test_near_the_goal_the_step_is_damped_far_from_it_dead_beat() -> None:
    """After a scan on the reference's grid within 3 tolerances (2 µm / 0.02° here: 6 µm,
    0.06°) the next step is damped, whatever that scan reads; otherwise dead-beat."""
    p = plan()
    near, off = [0.004, 0, 0, 0, 0, 0.01], [0.008, 0, 0, 0, 0, 0.01]

    def f(changed: bool = False, fitness: float = 0.95) -> float | None:
        return p.step_fraction(icp_fitness=fitness, changed=changed)

    p.update(near, pattern=COARSE)  # near on the coarse pattern: the reference's grid next
    assert f() == 1.0
    p.update(near, pattern=FULL)
    assert f() == 0.5 and f(changed=True) == 0.5 and f(fitness=0.5) is None
    p.update(off, pattern=FULL)
    assert f() == 1.0 and f(changed=True) == 0.5
    dead_beat = plan(near_step_fraction=1.0)
    dead_beat.update(near, pattern=COARSE)
    dead_beat.update(near, pattern=FULL)
    assert dead_beat.step_fraction(icp_fitness=0.95, changed=False) == 1.0
    with pytest.raises(ValueError, match="near_step_fraction"):
        FastParams(near_step_fraction=0.0)


def test_step_fraction_beyond_dead_beat_is_refused() -> None:
    with pytest.raises(ValueError, match="step_fraction"):
        FastParams(step_fraction=1.5)


# -- the loop, on a kinematic rig that offers patterns ----------------------------------------


def test_the_kinematic_rig_is_a_pattern_scanner() -> None:
    rig = PatternKinematicRig(TRIALS[2]["initial_pose"], noise=QUIET)
    assert isinstance(rig, PatternScanner) and scan_patterns(rig) == (FULL, COARSE)


@pytest.mark.parametrize("trial", [TRIALS[2], TRIALS[9]], ids=lambda t: f"test{t['test']}")
def test_fast_converges_in_far_fewer_scans_with_the_verdict_on_full_scans(trial) -> None:
    results = {}
    for strategy in ("paper", "fast"):
        rig = PatternKinematicRig(trial["initial_pose"], noise=QUIET)
        loop = make_loop(
            rig,
            trial["reference_pose"],
            lambda_t=trial["lambda_t"],
            lambda_r=trial["lambda_r"],
            strategy=strategy,
        )
        result = loop.run()
        assert result.state == "converged", (strategy, result.reason)
        true = pose_error(pose_to_T(trial["reference_pose"]), rig.true_T_oct_sample())
        assert np.linalg.norm(true[:3]) < 3 * TOL[0] and np.linalg.norm(true[3:]) < 3 * TOL[1]
        results[strategy] = (result, rig.scans)
    fast, scans = results["fast"]
    _, paper_scans = results["paper"]
    assert set(paper_scans) == {"full"}
    assert scans[0] == "full/4" and scans[-2:] == ["full", "full"]  # the verdict's scans
    # A full scan is 16x a coarse one: the full scans are what a pathologist waits for.
    assert scans.count("full") <= len(paper_scans) / 3, (scans, len(paper_scans))
    assert [r.pattern for r in fast.records] == scans


def test_a_loop_that_holds_to_verify_keeps_the_platform_still_and_judges_the_mean() -> None:
    """hold_to_verify in the loop: the scans that end in the verdict are taken with the
    platform still (no move between them, no 'blocked' failure for the zero step), and the
    verdict is their mean's; the truth is then within 3x the tolerance."""
    trial = TRIALS[2]
    noise = {"full": (0.0015, 0.015), "full/4": (0.01, 0.1)}  # ~ the tolerance at full
    rig = PatternKinematicRig(trial["initial_pose"], noise=noise)
    loop = make_loop(
        rig, trial["reference_pose"], strategy="fast", fast=FastParams(hold_to_verify=True)
    )
    result = loop.run()
    assert result.state == "converged", result.reason
    assert "at rest" in result.reason
    held = [r for r in result.records if r.pattern == "full" and r.step_scale == 0.0]
    assert len(held) >= 2 and result.records[-1].step_scale == 0.0
    assert all(not r.move_translation_mm.any() for r in held)
    true = pose_error(pose_to_T(trial["reference_pose"]), rig.true_T_oct_sample())
    assert np.linalg.norm(true[:3]) < 3 * TOL[0] and np.linalg.norm(true[3:]) < 3 * TOL[1]


def test_fast_never_converges_on_a_reference_pattern_noisier_than_the_tolerance() -> None:
    rig = PatternKinematicRig(
        TRIALS[2]["initial_pose"], noise={"full": (0.01, 0.1), "full/4": (0.0, 0.0)}
    )
    result = make_loop(rig, TRIALS[2]["reference_pose"], strategy="fast").run()
    assert result.state == "failed" and "noisier than the tolerance" in result.reason


def test_fast_brings_a_sample_at_the_border_into_view_paper_fails() -> None:
    trial = TRIALS[2]
    for strategy in ("paper", "fast"):
        rig = PatternKinematicRig(trial["initial_pose"], noise=QUIET)
        # "At the border" until the sample has come 0.5 mm closer to its reference.
        ref_t = np.asarray(trial["reference_pose"][:3])
        start = np.linalg.norm(np.asarray(trial["initial_pose"][:3]) - ref_t)
        rig.border_beyond_mm = (ref_t, start - 0.5)
        result = make_loop(rig, trial["reference_pose"], strategy=strategy).run()
        if strategy == "paper":
            assert result.state == "failed" and "border" in result.reason
        else:
            assert result.state == "converged", result.reason
            assert result.records[0].bringing_in and not result.records[-1].bringing_in


# -- the simulator's patterns ---------------------------------------------------------------
def test_simulated_patterns_take_their_a_scans_time_and_keep_the_session() -> None:
    rig = SimulatedRig(preset="half", realism="rig", seed=3)
    patterns = scan_patterns(rig.scanner)
    assert [p.name for p in patterns] == ["half", "half/2", "half/4"]
    for p in patterns:
        assert np.allclose(p.fov_mm, patterns[0].fov_mm, atol=1e-9)
        assert p.voxel_size_um[2] == patterns[0].voxel_size_um[2]  # depth sampling kept
        t0 = rig.clock.now_s()
        volume = rig.scanner.acquire_pattern(p)
        assert volume.shape == p.shape
        assert rig.clock.now_s() - t0 == pytest.approx(TELESTO_II.acquisition_s(p.shape))
    child = rig.scanner._patterns["half/4"]
    assert child.session == rig.scanner.session
    np.testing.assert_allclose(child.drift_mm(), rig.scanner.drift_mm())
    with pytest.raises(ValueError, match="patterns"):
        rig.scanner.acquire_pattern(PRESETS["full"])


# -- the simulator: samples put back partly outside the field of view -------------------------
def test_samples_put_back_partly_outside_the_view_are_brought_in_by_fast_only() -> None:
    from server.bench.demo import load_trials, run_trial

    trials = {t.test: t for t in load_trials(builtin="offset")}
    assert len(trials) == 6
    for test in (1, 6):  # the branch beyond x = 0, the fly beyond y = 0
        paper = run_trial(trials[test], preset="quarter", strategy="paper", realism="ideal")
        assert paper.state == "failed" and "border" in paper.reason
        fast = run_trial(trials[test], preset="quarter", strategy="fast", realism="ideal")
        assert fast.state == "converged" and not fast.false_converged, fast.reason
