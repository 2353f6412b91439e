"""The eye-to-hand solve (server.calibration.hand_eye) on synthetic poses: exact ones give the
truth back, noisy ones give it within the noise, and motions that cannot determine it are
refused with a sentence that says what to add."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.calibration.hand_eye import (
    METHODS,
    DegenerateMotionError,
    check_motions,
    residuals,
    solve_eye_to_hand,
    transform_error,
)
from server.devices.sim.rig import default_T_oct_base
from server.geometry.transforms import make_T, rotation_from_theta_u

#: The simulated rig's truth (the scanner looks down: a 180° turn about x, mounting errors).
A_TRUE = default_T_oct_base()
#: The sample's placement on the platform: turned and 2 mm above the pivot.
X_TRUE = make_T(Rotation.from_euler("zyx", [20, 5, -3], degrees=True).as_matrix(), [0.3, -0.2, 2])


def _poses(
    axes_deg: list[list[float]], *, rng: np.random.Generator | None = None, t_mm: float = 0.3
) -> list[np.ndarray]:
    """Platform poses: the start (identity) and one turned by each θu (deg) with a small
    displacement."""
    rng = rng or np.random.default_rng(0)
    out = [np.eye(4)]
    for r in axes_deg:
        R = rotation_from_theta_u(np.deg2rad(r))
        out.append(make_T(R, rng.uniform(-t_mm, t_mm, 3)))
    return out


def _observed(
    T_base_platform: list[np.ndarray],
    *,
    noise_deg: float = 0.0,
    noise_um: float = 0.0,
    rng: np.random.Generator | None = None,
) -> list[np.ndarray]:
    rng = rng or np.random.default_rng(1)
    out = []
    for Tb in T_base_platform:
        S = A_TRUE @ Tb @ X_TRUE
        E = make_T(rotation_from_theta_u(np.deg2rad(rng.normal(size=3) * noise_deg)))
        S = S.copy()
        S[:3, :3] = E[:3, :3] @ S[:3, :3]
        S[:3, 3] += rng.normal(size=3) * noise_um / 1000.0
        out.append(S)
    return out


SPREAD = [
    [8, 0, 0],
    [0, -8, 0],
    [0, 0, 8],
    [6, 6, 0],
    [-6, 0, 6],
    [0, 6, -6],
    [5, -5, 5],
    [-5, -5, -5],
]


@pytest.mark.parametrize("method", ["park", "horaud", "andreff", "daniilidis"])
def test_exact_poses_give_the_truth_back(method: str) -> None:
    Tb = _poses(SPREAD)
    sol = solve_eye_to_hand(Tb, _observed(Tb), method=method)  # type: ignore[arg-type]
    rot_deg, trans_um = transform_error(sol.T_oct_base, A_TRUE)
    assert rot_deg < 1e-8
    assert trans_um < 1e-6
    assert sol.residual_um < 1e-6
    assert sol.rotation_residual_deg < 1e-8
    assert np.allclose(sol.T_platform_sample, X_TRUE, atol=1e-9)
    assert sol.method == f"opencv-{method}"


def test_tsai_needs_large_turns_and_then_recovers_the_truth() -> None:
    small = _poses(SPREAD)
    with pytest.raises(DegenerateMotionError, match=r"17\.3°"):
        solve_eye_to_hand(small, _observed(small), method="tsai")
    large = _poses([[3 * v for v in r] for r in SPREAD[:6]])
    sol = solve_eye_to_hand(large, _observed(large), method="tsai")
    rot_deg, trans_um = transform_error(sol.T_oct_base, A_TRUE)
    assert rot_deg < 1e-8
    assert trans_um < 1e-6


def test_noisy_poses_give_the_truth_within_the_noise() -> None:
    # 0.005° and 1 µm per pose, 12° turns about spread axes: an error of about σ/θ (rad).
    rng = np.random.default_rng(5)
    axes = [[1.5 * v for v in r] for r in SPREAD] * 2
    Tb = _poses(axes, rng=rng)
    sol = solve_eye_to_hand(Tb, _observed(Tb, noise_deg=0.005, noise_um=1.0, rng=rng))
    rot_deg, trans_um = transform_error(sol.T_oct_base, A_TRUE)
    assert rot_deg < 0.02
    assert trans_um < 10.0
    # The residuals are of the noise's size, and name no pose as an outlier.
    assert 0.3 < sol.residual_um < 5.0
    assert sol.residual_translation_um.max() < 5.0
    assert sol.rotation_residual_deg < 0.03


def test_a_bad_pose_stands_out_in_its_residual() -> None:
    Tb = _poses(SPREAD)
    Ts = _observed(Tb)
    Ts[4] = Ts[4].copy()
    Ts[4][:3, 3] += [0.05, 0.0, 0.0]  # this measurement is 50 µm off
    sol = solve_eye_to_hand(Tb, Ts)
    assert int(np.argmax(sol.residual_translation_um)) == 4
    assert sol.residual_translation_um[4] > 20.0


def test_residuals_measure_predicted_against_measured() -> None:
    Tb = _poses(SPREAD[:3])
    Ts = _observed(Tb)
    off = make_T(rotation_from_theta_u(np.deg2rad([0.0, 0.0, 0.5])), [0.003, 0.0, 0.004])
    dt_um, dr_deg = residuals(
        T_oct_base=A_TRUE, T_platform_sample=X_TRUE, T_base_platform=Tb, T_oct_sample=Ts
    )
    assert np.allclose(dt_um, 0.0, atol=1e-9) and np.allclose(dr_deg, 0.0, atol=1e-9)
    dt_um, dr_deg = residuals(
        T_oct_base=off @ A_TRUE, T_platform_sample=X_TRUE, T_base_platform=Tb, T_oct_sample=Ts
    )
    assert np.allclose(dr_deg, 0.5, atol=1e-9)
    assert np.all(dt_um > 0.0)


def test_parallel_rotation_axes_are_refused_with_what_to_add() -> None:
    # Every motion about z (with displacements): the translation along z cannot be recovered;
    # nor when one motion leans 1.9° off z (a 0.2° turn about another axis).
    Tb = _poses([[0, 0, 5], [0, 0, -8], [0, 0, 12], [0, 0.2, 6]])
    with pytest.raises(DegenerateMotionError, match="parallel") as info:
        solve_eye_to_hand(Tb, _observed(Tb))
    assert "different axis" in str(info.value)
    exact = _poses([[0, 0, 5], [0, 0, -8], [0, 0, 12]])
    with pytest.raises(DegenerateMotionError, match="parallel"):
        solve_eye_to_hand(exact, _observed(exact))


def test_too_few_or_too_small_motions_are_refused() -> None:
    two = _poses(SPREAD[:1])
    with pytest.raises(DegenerateMotionError, match="at least 3"):
        solve_eye_to_hand(two, _observed(two))
    tiny = _poses([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    with pytest.raises(DegenerateMotionError, match="turn the platform"):
        check_motions(tiny)


def test_bad_inputs_are_value_errors() -> None:
    Tb = _poses(SPREAD[:3])
    with pytest.raises(ValueError, match="one each"):
        solve_eye_to_hand(Tb, _observed(Tb)[:-1])
    with pytest.raises(ValueError, match="unknown hand-eye method"):
        solve_eye_to_hand(Tb, _observed(Tb), method="magic")  # type: ignore[arg-type]
    bad = _observed(Tb)
    bad[1] = np.full((4, 4), np.nan)
    with pytest.raises(ValueError, match="not finite"):
        solve_eye_to_hand(Tb, bad)


def test_cli_names_every_method() -> None:
    from server.calibration.cli import HAND_EYE_METHODS

    assert set(HAND_EYE_METHODS) == set(METHODS)
