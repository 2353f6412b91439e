"""A deformed sample read from the rigid fit's residual map (issue 23): the smooth part of
the residual (``deformation``) says the sample deformed, the scanner's noise and a lost
layer do not; a verdict on it carries what no rigid pose can define."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation.deformation import correlated_residual_um
from server.estimation.quality import (
    DEFORMED_MIN_UM,
    DEFORMED_UNDEFINED,
    PoseQuality,
    change_words,
    rotation_defined_deg,
    translation_defined_mm,
)


def _surface(n_side: int = 60, spacing_mm: float = 0.03) -> np.ndarray:
    x, y = np.meshgrid(np.arange(n_side) * spacing_mm, np.arange(n_side) * spacing_mm)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def _smooth_field_mm(Y: np.ndarray, *, rms_um: float, corr_mm: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(40, 2)) / corr_mm
    phase = rng.uniform(0, 2 * np.pi, 40)
    f = np.cos(Y[:, :2] @ k.T + phase).sum(axis=1)
    return 1e-3 * rms_um * f / f.std()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_and_a_lost_layer_read_no_deformation(seed: int) -> None:
    Y = _surface()
    rng = np.random.default_rng(seed)
    r = 1e-3 * rng.normal(scale=4.0, size=len(Y)) + 0.010  # 4 µm noise, 10 µm layer lost
    d = correlated_residual_um(Y, r)
    assert d is not None and d < 0.5 * DEFORMED_MIN_UM


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_smooth_deformation_reads_through_the_noise(seed: int) -> None:
    Y = _surface()
    rng = np.random.default_rng(seed)
    field = _smooth_field_mm(Y, rms_um=4.0, corr_mm=1.0, seed=seed)
    r = field + 1e-3 * rng.normal(scale=4.0, size=len(Y))
    d = correlated_residual_um(Y, r)
    assert d is not None and 2.0 * DEFORMED_MIN_UM < d < 6.0


def _quality(deformation_um: float | None) -> PoseQuality:
    nan = np.full(3, np.nan)
    return PoseQuality(
        n_points=1000,
        eigenvalues_mm2=nan,
        eigen_ratios=nan[:2],
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.004,
        matched_reference_fraction=1.0,
        deformation_um=deformation_um,
        changed=True,
    )


def test_a_deformed_reading_leaves_its_pose_undefined_and_says_so() -> None:
    q = _quality(2.3)  # the deformed fly's reading
    assert rotation_defined_deg(q) == DEFORMED_UNDEFINED[1]
    assert translation_defined_mm(q) == DEFORMED_UNDEFINED[0]
    words = change_words(q)
    assert words is not None and "its surface deformed (2.3 µm rms" in words
    flat = _quality(0.9)  # the eroded fly's reading
    assert rotation_defined_deg(flat) == 0.0 and translation_defined_mm(flat) == 0.0
    assert "deformed (" not in (change_words(flat) or "")


def test_the_neighbour_sums_one_pass_is_the_kd_trees() -> None:
    """``fast.neighbourhood``'s double loop against two KD-trees' pairs: the same counts, the
    sums to rounding (a surface's points, a residual map on them)."""
    from server.estimation.fast.neighbourhood import neighbour_sums, neighbour_sums_plain

    rng = np.random.default_rng(3)
    Y = np.column_stack([rng.uniform(0.0, 3.0, (1500, 2)), rng.normal(0.0, 0.05, 1500)])
    v = rng.normal(0.0, 0.004, 1500)
    centres = Y[np.linspace(0, len(Y) - 1, 200).astype(int)]
    fast = neighbour_sums(centres, Y, v, radius_mm=0.3)
    plain = neighbour_sums_plain(centres, Y, v, radius_mm=0.3)
    np.testing.assert_array_equal(fast[0], plain[0])
    np.testing.assert_allclose(fast[1], plain[1], rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(fast[2], plain[2], rtol=1e-12, atol=0.0)
