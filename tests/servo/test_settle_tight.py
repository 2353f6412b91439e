"""A tolerance tighter than the method can measure (issue 23's ``settled``): the job ends
``settled`` with its bound where the bound is one the method earns at the tolerance it
promises, never ``failed`` for being as close as it can measure (an outside tester's fly at
0.5 µm / 0.005°, rig, half, fast: truly 1.2 µm and 0.01° off, bound ±5.4 µm and ±0.04°,
failed "beyond 10x the tolerance"; another run's ±4.9 µm had settled)."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.servo.bound import EndBound
from server.servo.params import PROMISED, JobState, ServoParams
from server.servo.settle import end_verdict, unsettled


def _bound(t_um: float, r_deg: float, *, n: int = 5) -> EndBound:
    return EndBound(
        estimate=np.zeros(6),
        bound_t_mm=t_um / 1000.0,
        bound_r_deg=r_deg,
        radius_t_mm=t_um / 1000.0,
        radius_r_deg=r_deg,
        n_scans=n,
    )


def test_a_tolerance_tighter_than_the_method_measures_settles_at_its_floor() -> None:
    tight = (0.0005, 0.005)
    ended = end_verdict(
        "stalled",
        "8 scans without 2 in a row",
        bound=_bound(5.4, 0.04),
        tol=tight,
        method="pca+icp",
    )
    assert ended.state == JobState.SETTLED, ended.why
    assert "back within ±0.04° and ±5 µm" in ended.why
    assert "is below what it can measure" in ended.why
    # a bound beyond 10x what the method promises still fails, and says against what
    wide = unsettled(_bound(60.0, 0.04), tol=tight, method="pca+icp")
    assert wide is not None and "beyond 10x what pca+icp promises" in wide
    failed = end_verdict(
        "stalled", "8 scans", bound=_bound(60.0, 0.04), tol=tight, method="pca+icp"
    )
    assert failed.state == JobState.FAILED


def test_at_or_above_the_promised_tolerance_the_rule_is_the_tolerances() -> None:
    default = PROMISED["pca+icp"]
    assert ServoParams(method="pca+icp", strategy="fast").tolerances() == default
    assert ServoParams(method="pca").tolerances() == PROMISED["pca"]
    words = unsettled(_bound(51.0, 0.1), tol=default, method="pca+icp")
    assert words is not None and "beyond 10x the tolerance" in words
    assert unsettled(_bound(49.0, 0.49), tol=default, method="pca+icp") is None
    # pca promises 20 µm and 0.3°: a bound of ±150 µm at a 5 µm tolerance is within 10x it
    assert unsettled(_bound(150.0, 2.0), tol=(0.005, 0.05), method="pca") is None
    # no method named: the tolerance itself, as before
    assert unsettled(_bound(5.4, 0.04), tol=(0.0005, 0.005)) is not None


def test_a_tight_tolerance_cuts_no_more_of_the_bounds_series_than_the_promise() -> None:
    """The bound leaves out scans whose correction since lies beyond ``MAX_STEP_TOLERANCES``
    tolerances (the robot's following, not the floor); at 0.5 µm the noise's own 1-2 µm steps
    cut the series to 1-3 scans, "too few to say how close" (the same fly failed so 4 runs in
    4): the cut is weighed against what the method promises (``usable_tolerances``)."""
    from types import SimpleNamespace
    from typing import Any, cast

    from kits.records_kit import still_record

    from server.servo.ending import run_bound
    from server.servo.settle import MIN_SCANS, usable_tolerances

    assert usable_tolerances((0.0005, 0.005), method="pca+icp") == PROMISED["pca+icp"]
    assert usable_tolerances((0.01, 0.1), method="pca+icp") == (0.01, 0.1)
    std = np.array([0.0003, 0.0003, 0.0003, 0.01, 0.01, 0.01])
    step = np.array([0.015, 0.0, 0.0, 0.0, 0.0, 0.0])  # 1.5 µm a step at Δt = 0.1 s
    # each scan's error the next step takes off (dead-beat), plus its noise: the same end
    noise = np.random.default_rng(3).normal(scale=0.0003, size=10)
    records = [
        dataclasses.replace(
            still_record(i, np.array([0.0015 * (10 - i) + noise[i], 0, 0, 0, 0, 0]), pose_std=std),
            sample_twist=step,
        )
        for i in range(10)
    ]
    run = SimpleNamespace(
        records=records,
        estimate=None,
        bound=None,
        limiter=SimpleNamespace(dt_s=0.1),
        own_pattern=SimpleNamespace(name="half", voxel_size_um=(40.0, 40.0, 3.5)),
        tracker=SimpleNamespace(tol_t_mm=0.0005, tol_r_deg=0.005),
        reference_model=None,
    )
    bound = run_bound(cast(Any, run), method="pca+icp")
    assert bound is not None and bound.n_scans >= MIN_SCANS, bound
    assert bound.changing is None, bound.changing
