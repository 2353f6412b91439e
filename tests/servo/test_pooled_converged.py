"""A still job's verdict says what its scans earn (issue 24): where the fast strategy's
verification ran out of scans without two in a row within the tolerance, but the mean of its
last scans lies within it and its own 95 % bound vouches for it, the job ends ``converged``
(the domain run's ants and standing core that ended ``settled`` while truly within:
±0.09-0.12° bounds, truly 0.017-0.031° off); a mean beyond the tolerance, a bound beyond
3x it, a drifting series or a method whose scans repeat their error (``pca``) earn none."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
from kits.kinematic import COARSE, FULL, TRIALS, PatternKinematicRig, make_loop
from kits.records_kit import still_record

from server.devices.presets import grid_window
from server.geometry.transforms import pose_error, pose_to_T
from server.servo.ending import _evidence
from server.servo.loop import JobState
from server.servo.pooled import pooled_words
from server.servo.strategy import FastPlan
from server.servo.trace_bound import records_bound

TRIAL = TRIALS[0]
TOL = (0.005, 0.05)  # pca+icp's tolerances (mm, deg)
STD = np.array([0.0005] * 3 + [0.015] * 3)  # each scan's own std (mm, deg), as ICP states it


class NoisyRollRig(PatternKinematicRig):
    """The kinematic rig whose full scans scatter by ``sigma_deg`` per rotation axis (0.5 µm
    in translation) around the truth, each stating ``STD``: a scan's rotation norm is
    within 0.05° about half the time, as the ant's roll is."""

    def __init__(self, initial_pose, *, sigma_deg: float) -> None:
        super().__init__(initial_pose, noise={"full": (0.0005, sigma_deg), "full/4": (0.005, 0.05)})

    def estimate(
        self,
        volume,
        *,
        platform_plane_hint=None,
        previous_T_oct_sample=None,
        predicted_T_oct_sample=None,
    ):
        est = super().estimate(volume)
        q = est.quality.__class__(**{**est.quality.__dict__, "pose_std": STD, "icp_fitness": 0.95})
        return est.__class__(**{**est.__dict__, "quality": q})


def _run(seed: int, *, sigma_deg: float = 0.035):
    rig = NoisyRollRig(TRIAL["initial_pose"], sigma_deg=sigma_deg)
    rig.rng = np.random.default_rng(seed)
    loop = make_loop(
        rig, TRIAL["reference_pose"], method="pca+icp", strategy="fast", max_iterations=100
    )
    result = loop.run()
    truth = pose_error(pose_to_T(TRIAL["reference_pose"]), rig.true_T_oct_sample())
    return result, 1000 * float(np.linalg.norm(truth[:3])), float(np.linalg.norm(truth[3:]))


def test_still_scans_whose_mean_is_within_the_tolerance_end_converged() -> None:
    pooled = 0
    for seed in range(8):
        result, t_um, r_deg = _run(seed)
        # None ends settled: a stall whose mean lies within the tolerance converges.
        assert result.state == JobState.CONVERGED, (seed, result.reason)
        # Honest: within the tolerance's 3x in truth (the bench's false converged).
        assert t_um <= 3000 * TOL[0] and r_deg <= 3 * TOL[1], (seed, t_um, r_deg)
        if "the mean of the last" in result.reason:
            pooled += 1
            b = result.bound
            assert b is not None and b.r_deg <= TOL[1] and b.bound_r_deg <= 3 * TOL[1]
            assert f"±{b.bound_r_deg:.2f}°" in result.reason  # its bound, said
            assert r_deg <= b.bound_r_deg and t_um <= 1000 * b.bound_t_mm  # and it holds
    # Half of these runs find no two scans in a row within 0.05° in eight (they settled).
    assert pooled >= 2, pooled


def test_scans_too_noisy_for_the_tolerance_still_settle() -> None:
    # 0.1° a scan per axis: the mean of eight is no closer than its bound allows.
    for seed in range(3):
        result, _, _ = _run(seed, sigma_deg=0.1)
        assert result.state != JobState.CONVERGED, (seed, result.reason)


def _bound(errors, *, std=STD):
    records = [still_record(i, e, pose_std=std) for i, e in enumerate(errors)]
    return records_bound(records, dt_s=0.5, own_pattern="full", tol=TOL, method="pca+icp")


#: Eight still scans of a roll that scatters ±0.06° about the truth: none within 0.05°.
ALTERNATING = [[0.0004, 0.0, 0.0, 0.06 * (-1) ** i, 0.01, 0.0] for i in range(8)]


def test_the_rule_on_still_records() -> None:
    why = "8 scans on the reference's grid without 2 in a row within 5 µm and 0.05°"
    b = _bound(ALTERNATING)
    assert b is not None and b.changing is None and b.r_deg < TOL[1]
    words = pooled_words(b, tol=TOL, method="pca+icp", why=why)
    assert words is not None and "the mean of the last 8 scans" in words and why in words
    # pca's frames repeat their error at one pose: no mean of them earns a converged.
    assert pooled_words(b, tol=TOL, method="pca", why=why) is None
    # A mean beyond the tolerance earns none.
    off = [[e[0], e[1], e[2], e[3] + 0.06, e[4], e[5]] for e in ALTERNATING]
    b_off = _bound(off)
    assert b_off is not None and b_off.r_deg > TOL[1]
    assert pooled_words(b_off, tol=TOL, method="pca+icp", why=why) is None
    # Nor a bound beyond 3x the tolerance (scans that say they are each ±0.1°).
    b_wide = _bound(ALTERNATING, std=np.array([0.0005] * 3 + [0.1] * 3))
    assert b_wide is not None and b_wide.judged[1] > 3 * TOL[1]
    assert pooled_words(b_wide, tol=TOL, method="pca+icp", why=why) is None
    # Nor too few scans.
    assert pooled_words(_bound(ALTERNATING[:3]), tol=TOL, method="pca+icp", why=why) is None


def test_the_references_draw_counts_against_a_mean() -> None:
    """The soak's ant (seed 1, test 13) ended `converged` on the mean of 6 scans quoting
    "±0.17°, within 3x the tolerance", truly 0.164° off: the bound less the reference's shared
    draw (the verdicts' ``judged``) was within 0.15°, the whole one not. A mean removes each
    scan's noise, not that draw: the whole bound must vouch."""
    why = "8 scans on the reference's grid without 2 in a row within 5 µm and 0.05°"
    b = _bound(ALTERNATING)
    assert b is not None and pooled_words(b, tol=TOL, method="pca+icp", why=why) is not None
    # The same scans with a reference whose own draw takes the whole bound past 3x.
    extra = 3 * TOL[1] - b.bound_r_deg + 0.015
    drawn = dataclasses.replace(
        b, bound_r_deg=b.bound_r_deg + extra, reference_r_deg=b.reference_r_deg + extra
    )
    assert drawn.judged[1] <= 3 * TOL[1] < drawn.bound_r_deg
    assert pooled_words(drawn, tol=TOL, method="pca+icp", why=why) is None


def test_a_drifting_series_earns_no_pooled_converged() -> None:
    # The roll walks 0.1° over the eight scans (twice the tolerance): no floor, no mean.
    drift = [[0.0004, 0.0, 0.0, -0.05 + 0.1 * i / 7, 0.0, 0.0] for i in range(8)]
    b = _bound(drift, std=np.array([0.0005] * 3 + [0.002] * 3))
    assert b is not None and b.changing is not None
    why = "8 scans without 2 in a row"
    assert pooled_words(b, tol=TOL, method="pca+icp", why=why) is None


def test_the_mean_ends_on_a_scan_that_carries_a_full_scans_evidence() -> None:
    """As a series' last scan must (``strategy``): a full scan, or a window with the whole
    sample inside and nothing beyond it (``whole_view``); a window without that evidence
    ends no converged: one full scan at rest is taken first (``ending.command_end``)."""
    plan = FastPlan(
        patterns=(FULL, COARSE),
        reference_pattern=FULL,
        tol_t_mm=TOL[0],
        tol_r_deg=TOL[1],
        regions=True,
    )
    window = grid_window(FULL, lo_mm=(3.0, 3.0), hi_mm=(5.0, 5.0))
    run = SimpleNamespace(plan=plan, own_pattern=FULL, window_words=None)
    assert _evidence(run, SimpleNamespace(pattern=FULL))
    assert _evidence(run, SimpleNamespace(pattern=window))  # it carries the evidence
    run.window_words = "the sample reaches beyond the window"
    assert not _evidence(run, SimpleNamespace(pattern=window))
    plan.take_full()
    assert plan.pattern() == FULL
