"""A tolerance tighter than the method can measure (issue 23's ``settled``): the job ends
``settled`` with its bound where the bound is one the method earns at the tolerance it
promises, never ``failed`` for being as close as it can measure (an outside tester's fly at
0.5 µm / 0.005°, rig, half, fast: truly 1.2 µm and 0.01° off, bound ±5.4 µm and ±0.04°,
failed "beyond 10x the tolerance"; another run's ±4.9 µm had settled)."""

from __future__ import annotations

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
