"""The simulated hexapod: kinematics, quantisation, repeatability, limits, faults, stop."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from server.data import paper_trials
from server.devices.interfaces import DeviceError, Hexapod, HexapodFaultError, HexapodLimitError
from server.devices.sim.hexapod import (
    AXES,
    SF3000_BS,
    STOPPED_BY_OPERATOR,
    HexapodProfile,
    SimulatedHexapod,
    T_from_q,
    q_from_T,
)
from server.geometry.transforms import apply_T, invert_T, theta_u

RES = SF3000_BS.resolution


def test_it_is_a_hexapod_with_the_sf3000_profile() -> None:
    hexapod = SimulatedHexapod()
    assert isinstance(hexapod, Hexapod)
    assert hexapod.connected
    assert hexapod.simulated
    assert hexapod.fault is None
    limits = hexapod.limits
    np.testing.assert_allclose(limits.q_max, [25.0, 50.0, 6.35, 18.0, 18.0, 30.0])
    np.testing.assert_allclose(limits.q_min, -np.asarray(limits.q_max))
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))
    np.testing.assert_array_equal(hexapod.T_base_platform(), np.eye(4))


_q = st.tuples(*(st.floats(-a, a) for a in (25.0, 50.0, 6.35, 18.0, 18.0, 30.0))).map(np.array)
_pivot = st.tuples(*(st.floats(-20.0, 20.0) for _ in range(3))).map(np.array)


@settings(max_examples=60, deadline=None)
@given(q=_q, pivot=_pivot)
def test_q_from_T_inverts_T_from_q(q: np.ndarray, pivot: np.ndarray) -> None:
    T = T_from_q(q, pivot_mm=pivot)
    np.testing.assert_allclose(q_from_T(T, pivot_mm=pivot), q, atol=1e-9)
    # The pivot sits at home + (X, Y, Z), whatever the rotation.
    np.testing.assert_allclose(apply_T(T, pivot[None])[0], pivot + q[:3], atol=1e-9)


def test_kinematics_is_the_documented_formula() -> None:
    q = np.array([1.0, -2.0, 0.5, 4.0, -3.0, 12.0])
    r = np.array([0.0, 1.0, 8.0])
    R = Rotation.from_euler("XYZ", q[3:], degrees=True).as_matrix()
    expected = np.eye(4)
    expected[:3, :3] = R
    expected[:3, 3] = q[:3] + r - R @ r
    np.testing.assert_allclose(T_from_q(q, pivot_mm=r), expected, atol=1e-12)
    # PI's order, U then V then W about the moving axes: R = Rx(U) Ry(V) Rz(W).
    Rz = Rotation.from_euler("z", 12.0, degrees=True)
    Ry = Rotation.from_euler("y", -3.0, degrees=True)
    Rx = Rotation.from_euler("x", 4.0, degrees=True)
    np.testing.assert_allclose((Rx * Ry * Rz).as_matrix(), R, atol=1e-12)


def test_relative_move_rotates_about_the_pivot() -> None:
    profile = HexapodProfile(pivot_mm=(0.0, 0.0, 2.0))  # e.g. at a sample's height
    hexapod = SimulatedHexapod(profile=profile, seed=1)
    hexapod.move_absolute([1.0, 2.0, -0.5, 2.0, -1.0, 5.0])
    T0, pivot0 = hexapod.T_base_platform(), hexapod.pivot_in_base_mm()
    t, rot = np.array([0.3, -1.2, 0.4]), np.array([3.0, -2.0, 6.0])
    hexapod.move_relative(translation_mm=t, rotation_deg=rot)
    T1 = hexapod.T_base_platform()
    # The pivot moved by the commanded translation only (up to the 0.2 µm resolution) ...
    np.testing.assert_allclose(hexapod.pivot_in_base_mm() - pivot0, t, atol=2e-4)
    np.testing.assert_allclose(apply_T(T1, [profile.pivot_mm])[0], pivot0 + t, atol=2e-4)
    # ... and the platform turned by the commanded θu, in the base frame.
    turned = np.rad2deg(theta_u(T1[:3, :3] @ T0[:3, :3].T))
    np.testing.assert_allclose(turned, rot, atol=1e-3)
    # A point away from the pivot moved on the arc about it.
    p = np.array([5.0, 0.0, 0.0])
    R = Rotation.from_rotvec(np.deg2rad(rot)).as_matrix()
    expected = pivot0 + t + R @ (apply_T(T0, [p])[0] - pivot0)
    np.testing.assert_allclose(apply_T(T1, [p])[0], expected, atol=1e-3)


def test_preview_matches_the_move_and_does_not_move() -> None:
    hexapod = SimulatedHexapod()
    q_preview = hexapod.q_after_relative(translation_mm=[0.1, 0.2, 0.3], rotation_deg=[1, 2, 3])
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))
    hexapod.move_relative(translation_mm=[0.1, 0.2, 0.3], rotation_deg=[1, 2, 3])
    np.testing.assert_array_equal(hexapod.q(), q_preview)


@pytest.mark.parametrize("axis", range(6))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_limit_faults_and_leaves_the_pose_unchanged(axis: int, sign: float) -> None:
    hexapod = SimulatedHexapod(seed=2)
    start = np.array([0.5, -0.5, 0.2, 1.0, -1.0, 2.0])
    hexapod.move_absolute(start)
    q0, true0, clock0 = hexapod.q(), hexapod.true_q(), hexapod.clock_s
    target = q0.copy()
    target[axis] = sign * (hexapod.limits.q_max[axis] + 0.01)
    with pytest.raises(HexapodLimitError) as info:
        hexapod.move_absolute(target)
    message = str(info.value)
    unit = "mm" if axis < 3 else "°"
    bound = hexapod.limits.q_max[axis]
    assert f"axis {AXES[axis]} target {target[axis]:.4f} {unit}" in message
    assert f"[{-bound:g}, {bound:g}]" in message
    np.testing.assert_array_equal(hexapod.q(), q0)
    np.testing.assert_array_equal(hexapod.true_q(), true0)
    assert hexapod.clock_s == clock0
    assert hexapod.fault == message.split("\n")[0]
    # Faulted: even a good move is refused, until the fault is cleared.
    with pytest.raises(HexapodFaultError, match="clear_fault"):
        hexapod.move_absolute(np.zeros(6))
    np.testing.assert_array_equal(hexapod.q(), q0)
    hexapod.clear_fault()
    assert hexapod.fault is None
    hexapod.move_absolute(np.zeros(6))
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))


def test_relative_move_past_a_limit_is_refused_whole() -> None:
    hexapod = SimulatedHexapod()
    hexapod.move_absolute([0.0, 0.0, 6.0, 0.0, 0.0, 0.0])
    with pytest.raises(HexapodLimitError, match="axis Z"):
        hexapod.move_relative(translation_mm=[1.0, 1.0, 1.0], rotation_deg=[0.0, 0.0, 0.0])
    np.testing.assert_array_equal(hexapod.q(), [0.0, 0.0, 6.0, 0.0, 0.0, 0.0])
    assert hexapod.fault is not None


def test_twist_above_the_speed_limits_is_refused() -> None:
    hexapod = SimulatedHexapod()
    with pytest.raises(HexapodLimitError, match="linear speed"):
        hexapod.move_twist(v_mm_s=[8.0, 6.1, 0.0], omega_deg_s=[0.0, 0.0, 0.0], dt_s=0.1)
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))
    hexapod.clear_fault()
    with pytest.raises(HexapodLimitError, match="angular speed"):
        hexapod.move_twist(v_mm_s=[0.0, 0.0, 0.0], omega_deg_s=[0.0, 0.0, 10.5], dt_s=0.1)
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))
    hexapod.clear_fault()
    # At the limit it moves: v dt of the pivot, ω dt about it; clock += the slowest axis.
    hexapod.move_twist(v_mm_s=[6.0, 8.0, 0.0], omega_deg_s=[0.0, 0.0, 10.0], dt_s=0.1)
    np.testing.assert_allclose(hexapod.q(), [0.6, 0.8, 0.0, 0.0, 0.0, 1.0], atol=1e-12)
    assert hexapod.clock_s == pytest.approx(0.1)


def test_reported_pose_is_quantised_and_true_pose_shows_repeatability() -> None:
    hexapod = SimulatedHexapod(seed=7)
    target = np.array([1.23456, -2.34567, 0.45678, 1.11111, -2.22222, 3.33333])
    reported, true = [], []
    for _ in range(200):
        hexapod.move_absolute(np.zeros(6))
        hexapod.move_absolute(target)
        reported.append(hexapod.q())
        true.append(hexapod.true_q())
    reported, true = np.array(reported), np.array(true)
    # Encoder values: exact multiples of the resolution, the nearest to the target, always.
    counts = reported / RES
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-6)
    assert np.all(np.abs(reported - target) <= RES / 2 + 1e-12)
    assert np.all(reported == reported[0])
    # The true pose spreads within the repeatability, uniformly (std = half-width / √3).
    error = true - reported
    half = SF3000_BS.repeatability
    assert np.all(np.abs(error) <= half + 1e-12)
    np.testing.assert_allclose(error.std(axis=0), half / np.sqrt(3), rtol=0.2)
    assert np.all(np.abs(error.mean(axis=0)) < 0.2 * half)
    # The true platform pose really differs from the reported one (it is ground truth).
    dT = invert_T(hexapod.T_base_platform()) @ hexapod.true_T_base_platform()
    assert 0 < np.abs(dT[:3, 3]).max() < 0.01


def test_repeatability_can_be_switched_off_and_seeds_reproduce() -> None:
    exact = SimulatedHexapod(repeatability=False)
    exact.move_absolute([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(exact.true_q(), exact.q())
    a, b = SimulatedHexapod(seed=5), SimulatedHexapod(seed=5)
    for hexapod in (a, b):
        hexapod.move_absolute([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(a.true_q(), b.true_q())


def test_a_step_below_the_resolution_does_not_move() -> None:
    hexapod = SimulatedHexapod()
    hexapod.move_relative(translation_mm=[0.00005, 0.0, 0.0], rotation_deg=[0.0001, 0.0, 0.0])
    np.testing.assert_array_equal(hexapod.q(), np.zeros(6))
    np.testing.assert_array_equal(hexapod.true_q(), np.zeros(6))
    assert hexapod.clock_s == 0.0


def test_move_duration_is_set_by_the_slowest_axis() -> None:
    hexapod = SimulatedHexapod()
    hexapod.move_absolute([2.0, 1.0, 0.0, 0.0, 0.0, 3.0])  # X: 0.2 s, W: 0.3 s
    assert hexapod.clock_s == pytest.approx(0.3)
    hexapod.move_absolute([0.0, 1.0, 0.0, 0.0, 0.0, 3.0])  # X: 0.2 s
    assert hexapod.clock_s == pytest.approx(0.5)


def test_stop_faults_until_cleared() -> None:
    hexapod = SimulatedHexapod()
    hexapod.stop()
    assert hexapod.fault == STOPPED_BY_OPERATOR
    with pytest.raises(HexapodFaultError, match=STOPPED_BY_OPERATOR):
        hexapod.move_relative(translation_mm=[1.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    hexapod.clear_fault()
    hexapod.move_relative(translation_mm=[1.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    np.testing.assert_allclose(hexapod.q()[0], 1.0)


def test_realtime_move_stops_from_another_thread_at_an_interpolated_pose() -> None:
    hexapod = SimulatedHexapod(realtime=True, slice_s=0.005)
    hexapod.move_absolute([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # 2 ms: a realtime move completes
    np.testing.assert_allclose(hexapod.q()[0], 0.02)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            hexapod.move_absolute([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 2 s at 10 mm/s
        except BaseException as exc:
            errors.append(exc)

    mover = threading.Thread(target=run)
    mover.start()
    deadline = time.monotonic() + 5.0
    while not hexapod.moving and time.monotonic() < deadline:
        time.sleep(0.001)
    time.sleep(0.02)
    hexapod.stop()
    mover.join(timeout=5.0)
    assert not mover.is_alive()
    assert len(errors) == 1
    assert isinstance(errors[0], HexapodFaultError)
    assert hexapod.fault == STOPPED_BY_OPERATOR
    assert not hexapod.moving
    # Halted part-way, on the straight line to the target, and the clock counts the part.
    x = hexapod.q()[0]
    assert 0.02 < x < 20.0
    np.testing.assert_array_equal(hexapod.q()[1:], np.zeros(5))
    assert hexapod.clock_s == pytest.approx(0.002 + (x - 0.02) / 10.0, abs=0.02)


def test_set_pivot_keeps_the_platform_still() -> None:
    hexapod = SimulatedHexapod(seed=4)
    hexapod.move_absolute([1.0, 2.0, 0.5, 0.0, 0.0, 0.0])
    T, T_true = hexapod.T_base_platform(), hexapod.true_T_base_platform()
    hexapod.set_pivot([0.0, 0.0, 3.0])
    np.testing.assert_allclose(hexapod.T_base_platform(), T, atol=1e-12)
    np.testing.assert_allclose(hexapod.true_T_base_platform(), T_true, atol=1e-12)
    np.testing.assert_allclose(hexapod.pivot_in_base_mm(), [1.0, 2.0, 3.5], atol=1e-12)
    hexapod.move_relative(translation_mm=[0.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 1.0])
    with pytest.raises(DeviceError, match="U = V = W = 0"):
        hexapod.set_pivot([0.0, 0.0, 0.0])


def _trials() -> list[dict]:
    return paper_trials()


def test_workspace_covers_every_initial_error_of_the_paper() -> None:
    # The default rig's OCT looks down: base = oct turned 180° about x.
    R_base_oct = Rotation.from_euler("x", 180.0, degrees=True).as_matrix()
    for trial in _trials():
        error = np.asarray(trial["initial_error"], dtype=np.float64)
        for R in (np.eye(3), R_base_oct):
            hexapod = SimulatedHexapod()
            t, rot = R @ error[:3], R @ error[3:]
            q = hexapod.q_after_relative(translation_mm=t, rotation_deg=rot)
            assert hexapod.limits.contains(q), f"test {trial['test']}: {q}"
            hexapod.move_relative(translation_mm=t, rotation_deg=rot)
            assert hexapod.fault is None
            hexapod.move_relative(translation_mm=-t, rotation_deg=-rot)  # and back
            np.testing.assert_allclose(hexapod.q(), np.zeros(6), atol=1e-3)


def test_a_realtime_stop_halts_at_its_own_instant_not_when_the_move_wakes() -> None:
    """The pose a stop reports is where the platform was at the stop, committed by the stop
    itself: the moving thread, which sleeps in slices, never moves it on afterwards. Before:
    the thread computed the halt from when it woke (a loaded machine moved it 0.038 mm on
    after a 200 e-stop)."""
    hexapod = SimulatedHexapod(realtime=True, slice_s=0.2)  # long slices: a late wake-up

    def move() -> None:
        with contextlib.suppress(HexapodFaultError):
            hexapod.move_absolute([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    mover = threading.Thread(target=move)
    t0 = time.monotonic()
    mover.start()
    deadline = time.monotonic() + 5.0
    while not hexapod.moving:
        assert time.monotonic() < deadline
        time.sleep(0.001)
    time.sleep(0.1)
    t_stop = time.monotonic()
    report = hexapod.stop()
    at_stop = hexapod.q()
    assert report.confirmed and report.q is not None
    np.testing.assert_array_equal(at_stop, report.q)
    # 10 mm/s from t0: within the time the thread took to start, and the stop's own call.
    assert 10.0 * (t_stop - t0) - 0.1 <= at_stop[0] <= 10.0 * (time.monotonic() - t0) + 1e-9
    mover.join(timeout=5.0)
    np.testing.assert_array_equal(hexapod.q(), at_stop)  # nothing moved after the stop
    assert not hexapod.moving
