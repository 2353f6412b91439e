"""Control law (SPEC §3): features, interaction matrices, both forms of the law, gains, the
step to the robot and the stop criteria. Conventions are settled by finite differences."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from server.geometry.transforms import (
    invert_T,
    make_T,
    pose_error,
    pose_to_T,
    rotation_from_theta_u,
    skew,
    theta_u,
)
from server.servo.features import (
    SERIES_BELOW_RAD,
    L_3d,
    L_3d_inv,
    L_theta_u,
    L_theta_u_inv,
    camera_feature_error,
    feature_error,
    interaction_matrix,
)
from server.servo.law import (
    AdaptiveGain,
    ConvergenceTracker,
    camera_twist,
    camera_twist_from_sample_twist,
    check_control_step,
    default_control_step_s,
    limited_pivot_motion,
    pivot_motion,
    sample_twist,
    sample_twist_from_camera_twist,
    saturate,
)

Array = npt.NDArray[np.float64]
# Per test, not a global profile: other test modules keep their own settings.
fast = settings(deadline=None, max_examples=60)

# Inputs from /work/shared/reference/table2.json: (initial_pose, initial_error, λt, λr);
# the reference pose is initial_pose + initial_error, component by component.
# fmt: off
TRIALS = {
    3: ([2.02, 6.83, 1.56, 23.1, 9.94, 10.28], [3.17, -5.23, -1.256, -11.318, -10.107, -18.866],
        3.0, 0.52),
    6: ([2.78, 5.93, 0.69, -2.69, 2.42, 15.92], [2.436, -2.071, -0.231, 0.045, -3.187, -23.596],
        2.0, 0.698),
    10: ([1.65, 6.71, 0.77, -4.25, 0.67, 14.15], [2.63, -4.23, 0.327, -8.88, -8.9, -22.26],
         0.8, 0.2),
}
# fmt: on


def trial(test: int) -> tuple[Array, Array, float, float]:
    initial, error, lt, lr = TRIALS[test]
    return pose_to_T(initial), pose_to_T(np.add(initial, error)), lt, lr


# A non-trivial hand-eye calibration: base z up, oct z down, plus a yaw and an offset.
R_OCT_BASE = Rotation.from_euler("xyz", [180.0, 4.0, 30.0], degrees=True).as_matrix()
T_OCT_BASE = make_T(R_OCT_BASE, [4.0, 4.5, 60.0])


@st.composite
def rotvecs(draw: st.DrawFn, max_deg: float = 170.0) -> Array:
    axis = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3)))
    if np.linalg.norm(axis) < 0.1:
        axis = np.array([0.3, -0.5, 0.8])
    angle = draw(st.one_of(st.floats(0.0, 1e-6), st.floats(0.0, math.radians(max_deg))))
    return axis / np.linalg.norm(axis) * angle


vec3 = st.tuples(*[st.floats(-10.0, 10.0)] * 3).map(np.array)
gains = st.floats(0.05, 5.0)


# --- features ------------------------------------------------------------------------------


@fast
@given(rotvecs())
def test_L_theta_u_inverse_is_exact_and_keeps_theta_u(phi: Array) -> None:
    np.testing.assert_allclose(L_theta_u(phi) @ L_theta_u_inv(phi), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(L_theta_u_inv(phi) @ phi, phi, atol=1e-14)
    np.testing.assert_allclose(L_theta_u(phi) @ phi, phi, atol=1e-14)


def test_series_and_closed_form_agree_at_the_switch() -> None:
    u = np.array([0.48, -0.6, 0.64])
    below, above = (SERIES_BELOW_RAD * (1 + s) * u for s in (-1e-9, 1e-9))
    for f in (L_theta_u, L_theta_u_inv):
        np.testing.assert_allclose(f(below), f(above), atol=1e-12)
    np.testing.assert_array_equal(L_theta_u(np.zeros(3)), np.eye(3))
    # The known first order at θ → 0: I - [θu]x / 2.
    tiny = 1e-7 * u
    np.testing.assert_allclose(L_theta_u(tiny), np.eye(3) - skew(tiny) / 2, atol=1e-15)


@fast
@given(rotvecs(), vec3)
def test_L_3d_inv_closed_form(phi: Array, t: Array) -> None:
    np.testing.assert_allclose(L_3d_inv(t, phi), np.linalg.inv(L_3d(t, phi)), atol=1e-10)


@fast
@given(rotvecs(179.0))
def test_theta_u_round_trips_through_scipy(phi: Array) -> None:
    np.testing.assert_allclose(theta_u(rotation_from_theta_u(phi)), phi, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(phi).as_matrix(), rotation_from_theta_u(phi))


@fast
@given(rotvecs(), rotvecs(), vec3, vec3)
def test_pose_error_is_minus_e_in_degrees(a: Array, b: Array, t: Array, t_ref: Array) -> None:
    T, T_ref = make_T(rotation_from_theta_u(a), t), make_T(rotation_from_theta_u(b), t_ref)
    e = feature_error(T, T_ref)
    R_e = T[:3, :3] @ T_ref[:3, :3].T  # takes the reference orientation to the current one
    np.testing.assert_allclose(e[3:], Rotation.from_matrix(R_e).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(e[:3], t - t_ref)
    expected = np.concatenate([-e[:3], -np.rad2deg(e[3:])])
    np.testing.assert_allclose(pose_error(T_ref, T), expected, atol=1e-9)


@fast
@given(rotvecs(), vec3)
def test_d_theta_u_dt_is_L_theta_u_omega(phi: Array, omega: Array) -> None:
    """Proof of the sign convention: Ṙ = [ω_o]x R, so R_e = R R*ᵀ is perturbed on the left."""
    R_e, h = rotation_from_theta_u(phi), 1e-6
    plus = theta_u(rotation_from_theta_u(omega * h) @ R_e)
    minus = theta_u(rotation_from_theta_u(-omega * h) @ R_e)
    np.testing.assert_allclose((plus - minus) / (2 * h), L_theta_u(phi) @ omega, atol=1e-6)
    np.testing.assert_allclose(interaction_matrix(phi)[3:, 3:], L_theta_u(phi))


def twist_hat(xi: Array) -> Array:
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = skew(xi[3:]), xi[:3]
    return M


@fast
@given(rotvecs(), rotvecs(), vec3, vec3, st.tuples(*[st.floats(-2.0, 2.0)] * 6).map(np.array))
def test_camera_form_e_c_dot_is_L_3d_v_c(
    a: Array, b: Array, t: Array, t_ref: Array, v_c: Array
) -> None:
    """The scanner moves by its own exponential of (v, ω) (its own frame), the sample stays:
    settles eq. 10's convention and the sample twist it is equivalent to."""
    T, T_ref = make_T(rotation_from_theta_u(a), t), make_T(rotation_from_theta_u(b), t_ref)

    def e_c_after(h: float) -> Array:
        T_now = invert_T(expm(twist_hat(v_c) * h)) @ T  # T_oct(t+h)_sample
        return camera_feature_error(feature_error(T_now, T_ref))

    h = 1e-6
    e_c_dot = (e_c_after(h) - e_c_after(-h)) / (2 * h)
    e = feature_error(T, T_ref)
    np.testing.assert_allclose(e_c_dot, L_3d(t, e[3:]) @ v_c, atol=2e-5)
    # The same motion through the sample twist and the sample-twist form.
    v_o, omega_o = sample_twist_from_camera_twist(v_c, t)
    e_dot = interaction_matrix(e[3:]) @ np.concatenate([v_o, omega_o])
    np.testing.assert_allclose(camera_feature_error(e_dot), e_c_dot, atol=2e-5)


# --- the two forms of the law -------------------------------------------------------------


def wrong_order_camera_twist(e: Array, t: Array, lt: float, lr: float) -> Array:
    """-Λ L_3D⁻¹ e_c: the mistake SPEC §3 warns about."""
    return -np.repeat([lt, lr], 3) * (L_3d_inv(t, e[3:]) @ camera_feature_error(e))


@fast
@given(vec3, rotvecs(), vec3, gains, gains)
def test_both_forms_give_the_same_sample_motion(
    e_t: Array, phi: Array, t: Array, lt: float, lr: float
) -> None:
    e = np.concatenate([e_t, phi])
    v_o, omega_o = sample_twist(e, lambda_t=lt, lambda_r=lr)
    np.testing.assert_allclose(v_o, -lt * e_t)
    np.testing.assert_allclose(omega_o, -lr * phi)
    v_c = camera_twist(e, t, lambda_t=lt, lambda_r=lr)
    for got, want in zip(sample_twist_from_camera_twist(v_c, t), (v_o, omega_o), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-10)
    np.testing.assert_allclose(camera_twist_from_sample_twist(v_o, omega_o, t), v_c, atol=1e-10)
    # The other order couples rotation into translation by (λr - λt) t x θu.
    wrong_v, _ = sample_twist_from_camera_twist(wrong_order_camera_twist(e, t, lt, lr), t)
    np.testing.assert_allclose(wrong_v - v_o, (lr - lt) * np.cross(t, phi), atol=1e-9)


Step = Callable[[Array, Array, float], Array]


def simulate(T0: Array, T_ref: Array, step: Step, *, dt: float, n: int) -> tuple[Array, Array]:
    """Ideal loop (noise-free, perfectly measured): errors (n+1, 6) and centroids (n+1, 3)."""
    T, errors, centroids = T0.copy(), [], []
    for _ in range(n + 1):
        errors.append(feature_error(T, T_ref))
        centroids.append(T[:3, 3].copy())
        T = step(T, errors[-1], dt)
    return np.array(errors), np.array(centroids)


def move_sample(T: Array, v_o: Array, omega_o: Array, dt: float) -> Array:
    """Centroid moves by v_o dt, body turns by exp(ω_o dt) about it (oct frame)."""
    return make_T(rotation_from_theta_u(omega_o * dt) @ T[:3, :3], T[:3, 3] + v_o * dt)


def sample_form(lt: float, lr: float) -> Step:
    return lambda T, e, dt: move_sample(T, *sample_twist(e, lambda_t=lt, lambda_r=lr), dt)


def camera_form(lt: float, lr: float, *, wrong_order: bool = False) -> Step:
    def step(T: Array, e: Array, dt: float) -> Array:
        t = T[:3, 3]
        if wrong_order:
            v_c = wrong_order_camera_twist(e, t, lt, lr)
        else:
            v_c = camera_twist(e, t, lambda_t=lt, lambda_r=lr)
        return move_sample(T, *sample_twist_from_camera_twist(v_c, t), dt)

    return step


def pivot_form(lt: float, lr: float, pivot_offset_mm: Array) -> Step:
    """Through the robot: pivot_motion in base (controller's R_oct_base), applied to the body
    in base with the true R_oct_base (the same: perfect calibration), measured in oct. The
    pivot moves with the platform, starting ``pivot_offset_mm`` from the centroid."""
    state: dict[str, Array] = {}

    def step(T_oct_sample: Array, e: Array, dt: float) -> Array:
        T_base_sample = invert_T(T_OCT_BASE) @ T_oct_sample
        if "pivot" not in state:
            state["pivot"] = T_base_sample[:3, 3] + pivot_offset_mm
        p_base = state["pivot"]
        v_o, omega_o = sample_twist(e, lambda_t=lt, lambda_r=lr)
        dp, rot_deg = pivot_motion(
            v_o=v_o,
            omega_o=omega_o,
            dt_s=dt,
            centroid_oct_mm=T_oct_sample[:3, 3],
            pivot_oct_mm=T_OCT_BASE[:3, :3] @ p_base + T_OCT_BASE[:3, 3],
            R_oct_base=R_OCT_BASE,
        )
        R = rotation_from_theta_u(np.deg2rad(rot_deg))
        M = make_T(R, p_base + dp - R @ p_base)  # x ↦ R (x - p) + p + Δp, in base
        state["pivot"] = p_base + dp
        return T_OCT_BASE @ M @ T_base_sample

    return step


def max_chord_deviation(centroids: Array) -> tuple[float, float]:
    chord = centroids[-1] - centroids[0]
    length = float(np.linalg.norm(chord))
    rel = centroids - centroids[0]
    off = rel - np.outer(rel @ chord / length**2, chord)
    return float(np.linalg.norm(off, axis=1).max()), length


def decay_rates(errors: Array, dt: float) -> Array:
    """Slope of log|e_i| against time, per component (over the samples above 1e-9)."""
    rates = []
    for i in range(6):
        keep = np.abs(errors[:, i]) > 1e-9
        time = np.arange(len(errors))[keep] * dt
        rates.append(np.polyfit(time, np.log(np.abs(errors[keep, i])), 1)[0])
    return np.array(rates)


def test_ideal_loop_decays_exponentially_and_moves_straight() -> None:
    T0, T_ref, lt, lr = trial(3)
    dt, n = 0.01, 500
    errors, centroids = simulate(T0, T_ref, sample_form(lt, lr), dt=dt, n=n)
    rates = decay_rates(errors, dt)
    np.testing.assert_allclose(rates[:3], -lt, rtol=0.03)
    np.testing.assert_allclose(rates[3:], -lr, rtol=0.03)
    # Exactly the discrete rate log(1 - λΔt)/Δt: the decay is decoupled, component by component.
    np.testing.assert_allclose(rates[:3], math.log(1 - lt * dt) / dt, rtol=1e-6)
    np.testing.assert_allclose(rates[3:], math.log(1 - lr * dt) / dt, rtol=1e-6)
    deviation, length = max_chord_deviation(centroids)
    assert length > 6.0
    assert deviation < 0.01 * length

    for other in (camera_form(lt, lr), pivot_form(lt, lr, np.array([3.0, -4.0, 0.0]))):
        other_errors, other_centroids = simulate(T0, T_ref, other, dt=dt, n=n)
        np.testing.assert_allclose(other_errors, errors, atol=1e-9)
        np.testing.assert_allclose(other_centroids, centroids, atol=1e-9)


def test_wrong_gain_order_curves_the_path() -> None:
    T0, T_ref, lt, lr = trial(3)
    _, centroids = simulate(T0, T_ref, camera_form(lt, lr, wrong_order=True), dt=0.01, n=500)
    deviation, length = max_chord_deviation(centroids)
    assert deviation > 0.05 * length


@pytest.mark.parametrize("test", [3, 6, 10])
def test_default_step_through_the_robot_is_exact(test: int) -> None:
    """Δt = 1/max(λ): translation dead-beat in one step, rotation x (1 - λrΔt) per step, the
    centroid straight, with 5 mm between pivot and centroid and rotation steps of degrees."""
    T0, T_ref, lt, lr = trial(test)
    dt = default_control_step_s(lt, lr)
    check_control_step(lt, lr, dt)
    errors, centroids = simulate(
        T0, T_ref, pivot_form(lt, lr, np.array([0.0, 3.0, 4.0])), dt=dt, n=8
    )
    np.testing.assert_allclose(errors[1:, :3], 0.0, atol=1e-9)
    ratios = np.linalg.norm(errors[1:, 3:], axis=1) / np.linalg.norm(errors[:-1, 3:], axis=1)
    np.testing.assert_allclose(ratios, 1 - lr * dt, rtol=1e-9)
    np.testing.assert_allclose(np.cross(errors[1:, 3:], errors[0, 3:]), 0.0, atol=1e-9)
    deviation, length = max_chord_deviation(centroids)
    assert deviation < 1e-9 * length


def test_stability_rule_matches_the_discrete_loop() -> None:
    T0, T_ref, lt, lr = trial(3)
    for lam_dt, converges, overshoots in (
        (0.9, True, False),
        (1.6, True, True),
        (2.2, False, True),
    ):
        dt = lam_dt / lt
        errors, _ = simulate(T0, T_ref, sample_form(lt, lr), dt=dt, n=12)
        assert (abs(errors[-1, 0]) < abs(errors[0, 0])) == converges
        assert bool(np.any(np.sign(errors[:, 0]) != np.sign(errors[0, 0]))) == overshoots
        if lam_dt >= 2:
            with pytest.raises(ValueError, match="unstable"):
                check_control_step(lt, lr, dt)
        else:
            check_control_step(lt, lr, dt)


def test_default_control_step() -> None:
    assert default_control_step_s(3.0, 0.52) == pytest.approx(1 / 3)
    assert default_control_step_s(0.8, 0.2) == pytest.approx(1.25)
    assert default_control_step_s(AdaptiveGain(4.0, 1.0, 10.0), 0.5) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="lambda_r"):
        check_control_step(0.1, 0.52, 4.0)
    with pytest.raises(ValueError, match="control step"):
        check_control_step(3.0, 0.52, 0.0)


# --- gains ---------------------------------------------------------------------------------


def test_adaptive_gain_shape() -> None:
    g = AdaptiveGain(lambda_0=4.0, lambda_inf=0.5, lambda_dot_0=30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e6) == pytest.approx(0.5)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-5)
    assert AdaptiveGain(2.0, 2.0, 1.0)(5.0) == 2.0
    for bad in ((1.0, 2.0, 1.0), (1.0, 0.0, 1.0), (2.0, 1.0, 0.0)):
        with pytest.raises(ValueError, match="adaptive gain"):
            AdaptiveGain(*bad)


@fast
@given(st.floats(0.0, 100.0), st.floats(0.0, 100.0))
def test_adaptive_gain_is_monotone(x: float, y: float) -> None:
    g = AdaptiveGain(lambda_0=3.0, lambda_inf=0.52, lambda_dot_0=5.0)
    lo, hi = sorted((x, y))
    assert 0.52 <= g(hi) <= g(lo) <= 3.0


def test_twists_evaluate_adaptive_gains_on_their_own_error_norm() -> None:
    gt, gr = AdaptiveGain(4.0, 1.0, 2.0), AdaptiveGain(1.0, 0.2, 3.0)
    e = np.array([3.0, 0.0, 4.0, 0.0, 0.1, 0.0])
    v_o, omega_o = sample_twist(e, lambda_t=gt, lambda_r=gr)
    np.testing.assert_allclose(v_o, -gt(5.0) * e[:3])
    np.testing.assert_allclose(omega_o, -gr(0.1) * e[3:])
    t = np.array([5.0, 2.0, 0.4])
    v_c = camera_twist(e, t, lambda_t=gt, lambda_r=gr)
    for got, want in zip(sample_twist_from_camera_twist(v_c, t), (v_o, omega_o), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    with pytest.raises(ValueError, match="gain"):
        sample_twist(e, lambda_t=0.0, lambda_r=0.5)


# --- to the robot --------------------------------------------------------------------------


@fast
@given(vec3, vec3, st.floats(1e-3, 2.0), st.floats(0.1, 10.0), st.floats(0.1, 10.0))
def test_saturate_keeps_direction_and_limits(
    dp: Array, dr: Array, dt: float, v_max: float, w_max: float
) -> None:
    t, r, scale = saturate(dp, dr, dt_s=dt, max_speed_mm_s=v_max, max_speed_deg_s=w_max)
    assert 0.0 < scale <= 1.0
    np.testing.assert_allclose(t, scale * dp)
    np.testing.assert_allclose(r, scale * dr)
    assert np.linalg.norm(t) <= v_max * dt * (1 + 1e-12)
    assert np.linalg.norm(r) <= w_max * dt * (1 + 1e-12)
    within = np.linalg.norm(dp) <= v_max * dt and np.linalg.norm(dr) <= w_max * dt
    assert (scale == 1.0) == within


def test_limited_pivot_motion_stays_on_the_straight_line() -> None:
    c, p = np.array([4.0, 4.5, 1.0]), np.array([4.0, 9.5, 1.0])
    v_o, omega_o = np.array([3.0, -6.0, 1.0]), np.deg2rad([5.0, -4.0, 20.0])
    dt, v_max, w_max = 1.0, 0.5, 2.0
    dp_b, rot_b, scale = limited_pivot_motion(
        v_o=v_o, omega_o=omega_o, dt_s=dt, centroid_oct_mm=c, pivot_oct_mm=p,
        R_oct_base=R_OCT_BASE, max_speed_mm_s=v_max, max_speed_deg_s=w_max,
    )  # fmt: skip
    assert 0 < scale < 1
    assert np.linalg.norm(dp_b) <= v_max * dt * (1 + 1e-9)
    assert np.linalg.norm(rot_b) <= w_max * dt * (1 + 1e-9)
    # Back in oct: the centroid moves along v_o and the body turns about ω_o.
    dp, rot = R_OCT_BASE @ dp_b, np.deg2rad(R_OCT_BASE @ rot_b)
    moved_c = rotation_from_theta_u(rot) @ (c - p) + p + dp
    np.testing.assert_allclose(np.cross(moved_c - c, v_o), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.cross(rot, omega_o), 0.0, atol=1e-12)
    assert np.linalg.norm(moved_c - c) == pytest.approx(scale * np.linalg.norm(v_o) * dt, rel=1e-6)


# --- stop criteria -------------------------------------------------------------------------


def err(t_mm: float, r_deg: float) -> Array:
    return np.array([t_mm, 0.0, 0.0, 0.0, 0.0, math.radians(r_deg)])


def test_converged_after_exactly_k_and_reset_by_one_outlier() -> None:
    tracker = ConvergenceTracker(k=3)
    inside, outside = err(0.0019, 0.019), err(0.0019, 0.021)
    assert [tracker.update(x) for x in (inside, inside)] == ["running", "running"]
    assert tracker.update(outside) == "running"
    assert [tracker.update(x) for x in (inside, inside)] == ["running", "running"]
    assert tracker.update(inside) == "converged"
    assert ConvergenceTracker(k=1).update(err(0.0021, 0.0)) == "running"


def test_diverging_after_k_grow_growths() -> None:
    tracker = ConvergenceTracker(k_grow=5)
    statuses = [tracker.update(err(0.1 + 0.02 * i, 1.0)) for i in range(6)]
    assert statuses == ["running"] * 5 + ["diverging"]
    tracker.reset()
    shrink_once = [0.1, 0.2, 0.3, 0.25, 0.35, 0.45, 0.55, 0.65]
    assert [tracker.update(err(x, 1.0)) for x in shrink_once][-1] == "running"
    rot = ConvergenceTracker(k_grow=2)
    assert [rot.update(err(0.1, d)) for d in (1.0, 1.2, 1.4)] == ["running", "running", "diverging"]


def test_not_fooled_by_micrometre_noise() -> None:
    rng = np.random.default_rng(7)
    noise = rng.normal(size=(3000, 6)) * np.array([1e-3] * 3 + [math.radians(0.01)] * 3)
    sequence = err(0.05, 0.5) + noise  # stalled above tolerance: running, never diverging
    assert {ConvergenceTracker().update(x) for x in sequence} == {"running"}
    # Without the epsilons the same noise does trip it: the epsilons are what protects.
    naive = ConvergenceTracker(grow_eps_mm=0.0, grow_eps_deg=0.0)
    assert "diverging" in {naive.update(x) for x in sequence}
