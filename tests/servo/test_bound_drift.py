"""A drift its scans show beyond their scatter, but a small part of the bound's own radius, is
carried by the bound rather than taken for a series with no floor (issue 23: the paper's
branch with ``pca`` failed "still changing" for 0.033° within a ±1.12° bound while truly
0.23° off); a drift the size of the radius still is no floor. A drift within the job's
tolerance is carried too (issue 24: changed test 4 failed on 3.1 µm at 10 µm); beyond it,
none."""

from __future__ import annotations

import numpy as np
from kits.records_kit import still_record

from server.servo.bound import end_bound, still_changing
from server.servo.params import JobState
from server.servo.settle import end_verdict
from server.servo.trace_bound import records_bound


def _series(drift_deg: float) -> np.ndarray:
    """10 scans: ``pca``-like, the turn about the view scattering by 0.8°, the tilts quiet
    (0.005°), one tilt drifting by ``drift_deg`` over the series."""
    rng = np.random.default_rng(5)
    sigma = np.array([0.01, 0.01, 0.002, 0.005, 0.005, 0.8])
    y = rng.normal(0.0, 1.0, (10, 6)) * sigma
    y[:, 4] += np.linspace(0.0, drift_deg, 10)
    return y


def test_a_small_drift_within_a_wide_bound_is_carried_not_a_missing_floor() -> None:
    y = _series(0.04)
    assert still_changing(y) is not None  # the t-test sees it: the tilt's scatter is tiny
    b = end_bound(y, moved=np.zeros_like(y), reference_share=1.0)
    quiet = end_bound(_series(0.0), moved=np.zeros_like(y), reference_share=1.0)
    assert b is not None and quiet is not None
    assert b.changing is None
    # carried: the end may sit the drift away from the series' mean
    assert b.bound_r_deg >= b.radius_r_deg + 0.04
    assert b.bound_r_deg > quiet.bound_r_deg


def test_a_drift_the_size_of_the_bound_is_still_no_floor() -> None:
    y = _series(1.5)
    b = end_bound(y, moved=np.zeros_like(y), reference_share=1.0)
    assert b is not None
    assert b.changing is not None and "θu_y" in b.changing


def test_a_small_drift_on_one_axis_is_carried_beside_axes_that_scatter_widely() -> None:
    """The paper's branch again (full preset): t_z moved 1 µm within a ±39 µm bound while
    t_x and t_y scattered by 10-20 µm; their noisy slopes are no change of the series."""
    rng = np.random.default_rng(9)
    sigma = np.array([0.02, 0.02, 0.0002, 0.3, 0.3, 0.8])
    y = rng.normal(0.0, 1.0, (10, 6)) * sigma
    y[:, 2] += np.linspace(0.0, 0.002, 10)
    assert still_changing(y) is not None
    b = end_bound(y, moved=np.zeros_like(y), reference_share=1.0)
    assert b is not None and b.changing is None


def test_a_drift_far_inside_the_methods_own_floor_is_carried() -> None:
    """The paper's fly with ``pca`` (test 6, full preset): t_y moved 3.4 µm over its last 10
    scans, beyond their scatter, while the method's error no scatter shows is 45 µm and its
    bound ±52 µm: the job failed "still changing" while truly 10 µm / 0.36° off. A change far
    inside what the estimate can resolve is no missing floor: the bound carries it."""
    rng = np.random.default_rng(11)
    sigma = np.array([0.002, 0.0003, 0.0003, 0.05, 0.05, 0.15])
    y = rng.normal(0.0, 1.0, (10, 6)) * sigma
    y[:, 1] += np.linspace(0.0, -0.0034, 10)
    words = still_changing(y)
    assert words is not None and "t_y" in words
    b = end_bound(y, moved=np.zeros_like(y), bias=(0.045, 0.5), reference_share=1.0)
    assert b is not None
    assert b.radius_t_mm < 2 * 0.0034  # the drift is beyond half the radius alone
    assert b.changing is None
    assert b.bound_t_mm >= 0.045 + b.radius_t_mm + 0.003  # carried: the drift is in it


def _drifting_records(drift_mm: float) -> list:
    """Five still scans (pca+icp, each ±0.3 µm and ±0.01°) whose t_x walks ``drift_mm``."""
    rng = np.random.default_rng(3)
    std = np.array([0.0003] * 3 + [0.01] * 3)
    errors = [
        np.concatenate(
            [[0.002 + drift_mm * i / 4], rng.normal(0, 0.0002, 2), rng.normal(0, 0.01, 3)]
        )
        for i in range(5)
    ]
    return [still_record(i, e, pose_std=std) for i, e in enumerate(errors)]


def test_a_drift_within_the_tolerance_is_carried_and_the_job_settles() -> None:
    """Changed test 4 (the branch shrunk 3 %, 10 µm / 0.1°): its last 5 scans met the
    tolerance, t_x moved 3.1 µm over them, beyond their scatter, and the job failed "still
    changing" while truly 5.1 µm / 0.067° off. A sample that moved by less than the
    tolerance over its last scans has a floor the bound can carry."""
    tol = (0.010, 0.1)
    records = _drifting_records(0.0031)
    assert still_changing(np.array([r.error for r in records])) is not None  # the t-test sees it
    b = records_bound(records, dt_s=0.5, own_pattern="full", tol=tol, method="pca+icp")
    assert b is not None and b.changing is None
    assert b.bound_t_mm >= b.t_mm + b.radius_t_mm + 0.003  # the drift, carried
    ended = end_verdict("stalled", "stopped", bound=b, tol=tol, method="pca+icp")
    state, why = ended.state, ended.why
    assert state == JobState.SETTLED, why


def test_a_drift_beyond_the_tolerance_is_still_no_floor() -> None:
    tol = (0.010, 0.1)
    b = records_bound(
        _drifting_records(0.015), dt_s=0.5, own_pattern="full", tol=tol, method="pca+icp"
    )
    assert b is not None and b.changing is not None and "t_x" in b.changing
    ended = end_verdict("stalled", "stopped", bound=b, tol=tol, method="pca+icp")
    state, why = ended.state, ended.why
    assert state == JobState.FAILED and "still changing" in why
