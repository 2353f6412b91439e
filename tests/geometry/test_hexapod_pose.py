"""PI's hexapod pose (X, Y, Z mm, U, V, W deg about the pivot) <-> ``T_base_platform``, in the
one place the simulator, the GCS emulator and the PI driver share."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from server.devices.sim import hexapod as sim_hexapod
from server.geometry.hexapod_pose import (
    T_from_q,
    q_after_pivot_move,
    q_from_T,
    rotation_from_uvw,
    uvw_from_rotation,
)
from server.geometry.transforms import apply_T, theta_u

_q = st.tuples(*(st.floats(-a, a) for a in (25.0, 50.0, 6.35, 18.0, 18.0, 30.0))).map(np.array)
_pivot = st.tuples(*(st.floats(-20.0, 20.0) for _ in range(3))).map(np.array)
_small = st.tuples(*(st.floats(-2.0, 2.0) for _ in range(3))).map(np.array)


def _about(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    return Rotation.from_rotvec(np.deg2rad(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()


@settings(max_examples=80, deadline=None)
@given(q=_q, pivot=_pivot)
def test_pose_round_trips(q: np.ndarray, pivot: np.ndarray) -> None:
    T = T_from_q(q, pivot_mm=pivot)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(q_from_T(T, pivot_mm=pivot), q, atol=1e-9)
    np.testing.assert_allclose(T_from_q(q_from_T(T, pivot_mm=pivot), pivot_mm=pivot), T, atol=1e-9)
    # The pivot sits at its home position + (X, Y, Z), whatever U, V, W are.
    np.testing.assert_allclose(apply_T(T, pivot[None])[0], pivot + q[:3], atol=1e-9)


def test_rotations_follow_pis_order_about_the_moving_axes() -> None:
    """PI: U, then V, then W, about rotational axes that move with the platform: V turns about
    the y axis as U left it, W about the z axis as U and V left it."""
    U, V, W = 10.0, -12.0, 25.0
    x, y, z = np.eye(3)
    R_u = _about(x, U)
    R_uv = _about(R_u @ y, V) @ R_u  # V about the once-rotated y
    R_uvw = _about(R_uv @ z, W) @ R_uv  # W about the twice-rotated z
    np.testing.assert_allclose(rotation_from_uvw([U, V, W]), R_uvw, atol=1e-12)
    # ... which is R = Rx(U) Ry(V) Rz(W) (and not the fixed-axis product Rz(W) Ry(V) Rx(U)).
    np.testing.assert_allclose(R_uvw, _about(x, U) @ _about(y, V) @ _about(z, W), atol=1e-12)
    fixed_axes = _about(z, W) @ _about(y, V) @ _about(x, U)
    assert np.rad2deg(np.linalg.norm(theta_u(fixed_axes.T @ R_uvw))) > 1.0
    np.testing.assert_allclose(uvw_from_rotation(R_uvw), [U, V, W], atol=1e-9)


@pytest.mark.parametrize("k", [3, 4, 5])
def test_a_single_rotation_turns_about_the_pivot(k: int) -> None:
    pivot = np.array([3.0, -2.0, 8.0])
    q = np.zeros(6)
    q[k] = 7.0
    T = T_from_q(q, pivot_mm=pivot)
    axis = np.eye(3)[k - 3]
    np.testing.assert_allclose(T[:3, :3], _about(axis, 7.0), atol=1e-12)
    np.testing.assert_allclose(apply_T(T, pivot[None])[0], pivot, atol=1e-12)  # a fixed point


@settings(max_examples=60, deadline=None)
@given(q=_q.map(lambda q: q * 0.5), pivot=_pivot, t=_small, r=_small)
def test_relative_move_displaces_the_pivot_and_turns_about_it(
    q: np.ndarray, pivot: np.ndarray, t: np.ndarray, r: np.ndarray
) -> None:
    q1 = q_after_pivot_move(q, translation_mm=t, rotation_deg=r, pivot_mm=pivot)
    T0, T1 = T_from_q(q, pivot_mm=pivot), T_from_q(q1, pivot_mm=pivot)
    np.testing.assert_allclose(q1[:3] - q[:3], t, atol=1e-9)  # the pivot moved by t
    R_move = T1[:3, :3] @ T0[:3, :3].T  # the turn, in the base frame
    np.testing.assert_allclose(np.rad2deg(theta_u(R_move)), r, atol=1e-7)


def test_the_simulator_uses_this_module() -> None:
    assert sim_hexapod.T_from_q is T_from_q
    assert sim_hexapod.q_from_T is q_from_T
    hexapod = sim_hexapod.SimulatedHexapod(repeatability=False)
    hexapod.move_absolute([1.0, -2.0, 0.5, 4.0, -3.0, 12.0])
    np.testing.assert_allclose(hexapod.T_base_platform(), T_from_q(hexapod.q()), atol=1e-12)
