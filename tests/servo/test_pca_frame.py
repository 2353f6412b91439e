"""``pca``'s frame error that repeats at one pose (issue 23, point 2; ``servo.pca_frame``): the
first-order eigenvector perturbation it is built on, against a Monte Carlo of PCA itself, and
the bound it widens: an elongated sample's (the ant's) roll about its long axis, one frame
draw off, is covered and no longer converged; a round one's (a fly's) bound widens by a
fifth of the ant's at most."""

from __future__ import annotations

import numpy as np
import pytest
from kits.kinematic import TRIALS, PatternKinematicRig, make_loop

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.pca import pca_frame
from server.geometry.transforms import pose_error, pose_to_T, theta_u
from server.servo import ending
from server.servo.loop import JobState
from server.servo.pca_frame import PCA_DEPTH_ERROR_MM, cloud_repeat_deg2, frame_std_deg

#: The ant's and a fly's clouds at the full preset (paper trials 9 and 4, ``rig``): their
#: covariance eigenvalues (mm²) and point counts.
ANT = (np.array([0.502, 0.0294, 0.0039]), 2561)
FLY = (np.array([0.414, 0.144, 0.005]), 5726)
BEAM = np.array([0.0, 0.0, 1.0])


def _monte_carlo_std_deg(lam: np.ndarray, n: int, *, draws: int, seed: int) -> np.ndarray:
    """The std (deg) of a PCA frame's turn about its own axes when each of the ``n`` points'
    depth (along e3, the beam) is off by N(0, σ_ε²) anew: the cloud's points fixed, its
    frame with no error first."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3)) * np.sqrt(lam)
    P = (P - P.mean(axis=0)) @ np.linalg.inv(np.linalg.cholesky(np.cov(P.T))).T * np.sqrt(lam)
    R0 = pca_frame(P).T_oct_sample[:3, :3]
    turns = []
    for _ in range(draws):
        Q = P.copy()
        Q[:, 2] += rng.normal(0.0, PCA_DEPTH_ERROR_MM, n)
        R = pca_frame(Q, R_reference=R0).T_oct_sample[:3, :3]
        turns.append(np.rad2deg(theta_u(R0.T @ R)))
    return np.std(np.array(turns), axis=0)


@pytest.mark.parametrize(("cloud", "seed"), [(ANT, 1), (FLY, 2)], ids=["ant", "fly"])
def test_the_first_order_frame_error_matches_pca_itself(cloud, seed) -> None:
    lam, n = cloud
    model = frame_std_deg(lam, n_points=n, beam=BEAM)
    assert model is not None
    seen = _monte_carlo_std_deg(lam, n, draws=300, seed=seed)
    # About the two out-of-plane axes, where the depth error turns the frame: the first-order
    # figure within 20 % of PCA's own (the noise also raises λ3, which narrows e1's gap).
    assert np.allclose(seen[:2], model[:2], rtol=0.2), (seen, model)
    assert model[2] < 0.01 and seen[2] < 0.05, (seen, model)  # the beam's own turn: none


def test_an_elongated_sample_holds_its_roll_weakly() -> None:
    """The ant's roll about its long axis, √λ2 / (λ2 − λ3): several times a fly's."""
    ant = frame_std_deg(ANT[0], n_points=ANT[1], beam=BEAM)
    fly = frame_std_deg(FLY[0], n_points=FLY[1], beam=BEAM)
    assert ant is not None and fly is not None
    assert ant[0] > 0.3 and ant[0] > 3.0 * fly[0], (ant, fly)
    assert frame_std_deg([0.5, 0.5, 0.5], n_points=ANT[1], beam=BEAM) is not None
    assert frame_std_deg([np.nan] * 3, n_points=3, beam=BEAM) is None


def _reference_term(test: int) -> np.ndarray:
    """The term's variances (deg²) from paper trial ``test``'s reference cloud (``rig``, half
    preset), as ``servo.ending`` takes them."""
    trial = next(t for t in load_trials() if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig", method="pca")
    v = cloud_repeat_deg2(setup.reference.estimator.reference.core_points_mm)
    assert v is not None
    return v


def test_the_ants_reference_cloud_holds_its_roll_weakly() -> None:
    """From the simulated scans themselves: the ant's (trial 9) roll about its long axis
    several times a fly's (trial 4), and most of the ant's term."""
    ant, fly = np.sqrt(_reference_term(9)), np.sqrt(_reference_term(4))
    assert ant[0] > 3.0 * fly[0] and ant[0] > 4.0 * max(ant[1], ant[2]), (ant, fly)


class FrameRig(PatternKinematicRig):
    """The noisy kinematic rig whose estimate carries a cloud of eigenvalues ``lam`` (``n``
    points) and a frame turned ``bias_deg`` about the sample's first axis (its long one) at
    every scan: the reference's frame draw against the end's, which no scatter shows."""

    def __init__(self, initial_pose, *, cloud, bias_deg: float, seed: int) -> None:
        super().__init__(initial_pose, noise={"full": (0.002, 0.05), "full/4": (0.002, 0.05)})
        self.rng = np.random.default_rng(seed)
        self.lam, self.n_points = cloud
        self.turn = pose_to_T([0.0, 0.0, 0.0, bias_deg, 0.0, 0.0])

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        q = est.quality.__class__(
            **{
                **est.quality.__dict__,
                "eigenvalues_mm2": self.lam,
                "eigen_ratios": self.lam[:2] / self.lam[1:],
            }
        )
        T = est.T_oct_sample @ self.turn
        return est.__class__(**{**est.__dict__, "T_oct_sample": T, "quality": q})


def _end(cloud, *, bias_deg: float, seed: int):
    trial = TRIALS[0]
    rig = FrameRig(trial["initial_pose"], cloud=cloud, bias_deg=bias_deg, seed=seed)
    result = make_loop(rig, trial["reference_pose"], method="pca", max_iterations=200).run()
    truth = pose_error(pose_to_T(trial["reference_pose"]), rig.true_T_oct_sample())
    return result, float(np.linalg.norm(truth[3:]))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_ants_roll_one_frame_draw_off_is_bounded_and_not_converged(seed) -> None:
    """Paper trial 9's end: the ant truly 0.94-1.06° off about its long axis where its scans
    agree within 0.05° (before this term: converged beyond 3x the 0.3° tolerance, its
    bound short of the truth)."""
    result, r_deg = _end(ANT, bias_deg=1.2, seed=seed)
    assert r_deg > 0.9, r_deg
    b = result.bound
    assert b is not None
    assert result.state == JobState.SETTLED, result.reason
    assert r_deg <= b.bound_r_deg <= 3.0, (r_deg, b)


@pytest.mark.parametrize(("cloud", "least", "most"), [(ANT, 0.5, 2.0), (FLY, 0.0, 0.25)])
def test_the_term_widens_the_ants_bound_not_a_round_samples(
    monkeypatch: pytest.MonkeyPatch, cloud, least: float, most: float
) -> None:
    """The same end with no repeating frame error, the term on and off: the ant's rotation
    bound widens by ~1°, a fly's by a fifth of that at most."""
    on, _ = _end(cloud, bias_deg=0.0, seed=0)
    monkeypatch.setattr(ending, "pca_repeat_deg2", lambda run: None)
    off, _ = _end(cloud, bias_deg=0.0, seed=0)
    assert on.bound is not None and off.bound is not None
    wider = on.bound.bound_r_deg - off.bound.bound_r_deg
    assert least <= wider <= most, (on.bound, off.bound)
