"""The 95 % bound of a job's end (issue 23, point 2), pure: it holds for the truth in at least
95 % of draws and is no vacuous radius; few scans widen it; a drift or a jump in the series
is told from a still one."""

from __future__ import annotations

import numpy as np
import pytest

from server.servo.bound import EndBound, end_bound, still_changing


def _draws(
    *, n: int, sigma: np.ndarray, draws: int, seed: int
) -> list[tuple[np.ndarray, EndBound]]:
    """(truth, bound) per draw: a true final error x, a reference whose own estimate erred by
    one scan's noise (every estimate is taken against it), n scans of x through it."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        x = rng.normal(0.0, 1.0, 6) * sigma * 0.5
        reference = rng.normal(0.0, 1.0, 6) * sigma
        y = x + reference + rng.normal(0.0, 1.0, (n, 6)) * sigma
        b = end_bound(y, moved=np.zeros((n, 6)))
        assert b is not None
        out.append((x, b))
    return out


@pytest.mark.parametrize("n", [4, 6, 10])
def test_the_bound_holds_for_the_truth_in_95_percent_of_draws(n: int) -> None:
    sigma = np.array([0.01, 0.004, 0.002, 0.3, 0.1, 0.05])  # unequal axes (mm, deg)
    held, radii = 0, []
    for x, b in _draws(n=n, sigma=sigma, draws=600, seed=n):
        held += np.linalg.norm(x[:3]) <= b.bound_t_mm and np.linalg.norm(x[3:]) <= b.bound_r_deg
        radii.append(b.radius_r_deg)
    assert held / 600 >= 0.95
    # Not a vacuous radius: within 6x one scan's largest axis std on average.
    assert np.mean(radii) < 6 * sigma[3:].max()


def test_few_scans_give_a_wider_bound() -> None:
    sigma = np.full(6, 0.1)
    few = np.mean([b.radius_r_deg for _, b in _draws(n=3, sigma=sigma, draws=300, seed=1)])
    many = np.mean([b.radius_r_deg for _, b in _draws(n=10, sigma=sigma, draws=300, seed=1)])
    assert few > 1.3 * many


def test_one_scan_has_no_bound_without_its_own_std() -> None:
    assert end_bound(np.zeros((1, 6)), moved=np.zeros((1, 6))) is None
    one = end_bound(np.zeros((1, 6)), moved=np.zeros((1, 6)), stds=np.full((1, 6), 0.001))
    assert one is not None and one.bound_t_mm > 0.0


def test_the_steps_after_each_scan_bring_it_to_the_end() -> None:
    # The scans saw 1, 0.75, 0.5, 0.25 mm in x and after each the loop took 0.25 mm out: the
    # end is 0 whichever scan one reads, so the estimate is 0, not their mean of 0.62 mm
    # (and the calibration's share of the steps taken out is small).
    left = np.array([[1.0], [0.75], [0.5], [0.25]])
    e = left * np.array([[1.0, 0, 0, 0, 0, 0]])
    moved = -e
    noise = np.random.default_rng(3).normal(0, 1e-4, (4, 6))
    b = end_bound(e + moved + noise, moved=moved)
    assert b is not None
    assert b.t_mm < 0.001
    assert b.bound_t_mm < 0.03  # sin 2° of the mean step taken out: 22 µm


def test_a_still_series_is_not_changing_a_drift_or_a_jump_is() -> None:
    rng = np.random.default_rng(11)
    sigma = np.array([0.01] * 3 + [0.3] * 3)
    still = [still_changing(rng.normal(0, 1, (10, 6)) * sigma) for _ in range(400)]
    assert sum(w is not None for w in still) / 400 <= 0.08  # 5 % over all six axes
    drift = rng.normal(0, 1, (10, 6)) * sigma + np.outer(np.arange(10), [0, 0, 0, 0, 0, 0.3])
    words = still_changing(drift)
    assert words is not None and "θu_z" in words
    jump = rng.normal(0, 1, (10, 6)) * sigma + np.outer(np.arange(10) >= 5, [0.06, 0, 0, 0, 0, 0])
    words = still_changing(jump)
    assert words is not None and "t_x" in words


def _calibrated_draws(*, n: int, scatter: float, draws: int, seed: int, prior) -> list:
    """(truth, bound) per draw from an estimator that states σ while its scans scatter by
    ``scatter`` x σ, about a reference that erred by 0.3 of one scan's variance."""
    rng = np.random.default_rng(seed)
    sigma = np.array([0.0005] * 3 + [0.02] * 3)  # pca+icp's σ at rig (mm, deg)
    sd = scatter * sigma
    out = []
    for _ in range(draws):
        x = rng.normal(0.0, 1.0, 6) * sd
        reference = rng.normal(0.0, 1.0, 6) * sd * np.sqrt(0.3)
        y = x + reference + rng.normal(0.0, 1.0, (n, 6)) * sd
        b = end_bound(
            y,
            moved=np.zeros((n, 6)),
            stds=np.tile(sigma, (n, 1)),
            reference_share=0.3,
            prior=prior,
        )
        assert b is not None
        out.append((x, b))
    return out


def _held(draws: list) -> float:
    return float(
        np.mean(
            [
                np.linalg.norm(x[:3]) <= b.bound_t_mm and np.linalg.norm(x[3:]) <= b.bound_r_deg
                for x, b in draws
            ]
        )
    )


@pytest.mark.parametrize("n", [2, 3, 5])
def test_a_calibrated_std_narrows_few_scans_bound_and_it_still_holds(n: int) -> None:
    # Scans scattering by sqrt(5) σ, as the calibration says: the pooled bound holds in 95 %
    # and is narrower than the few scans' scatter alone on their n − 1 degrees of freedom.
    pooled = _calibrated_draws(n=n, scatter=np.sqrt(5.0), draws=400, seed=n, prior=(5.0, 8.0))
    alone = _calibrated_draws(n=n, scatter=np.sqrt(5.0), draws=400, seed=n, prior=None)
    assert _held(pooled) >= 0.95
    assert np.median([b.radius_r_deg for _, b in pooled]) < 0.8 * np.median(
        [b.radius_r_deg for _, b in alone]
    )


def test_a_scatter_beyond_the_calibration_still_widens_the_bound() -> None:
    # A vibrating run: scans 3x as scattered as the calibration says; its own scatter widens
    # the pooled bound (and at 5 scans it still holds for most draws).
    calm = _calibrated_draws(n=5, scatter=np.sqrt(5.0), draws=300, seed=7, prior=(5.0, 8.0))
    shaken = _calibrated_draws(n=5, scatter=3 * np.sqrt(5.0), draws=300, seed=7, prior=(5.0, 8.0))
    ratio = np.median([b.radius_r_deg for _, b in shaken]) / np.median(
        [b.radius_r_deg for _, b in calm]
    )
    assert ratio > 1.8
    assert _held(shaken) >= 0.8
