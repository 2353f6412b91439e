"""``fast.segmentation.median_keep`` by sorted columns against the sorting network's mask (its
former kernel) and numpy's (``segmentation.median_filter``), ties, infinities and NaNs
included (issue 27)."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation import segmentation
from server.estimation.fast import segmentation as segmentation_fast

pytestmark = pytest.mark.skipif(not segmentation_fast.available, reason="numba missing")


def _network(image: np.ndarray, valid: np.ndarray, tolerance: float) -> np.ndarray:
    out = np.empty(image.shape, np.bool_)
    p = np.pad(image, 1, mode="edge")
    segmentation_fast._median_keep(p, valid, image.dtype.type(tolerance), out)
    return out


def _numpy(image: np.ndarray, valid: np.ndarray, tolerance: float) -> np.ndarray:
    med = segmentation.median_filter(image, 3)
    return valid & (np.abs(image - med) <= tolerance)


def _image(rng: np.random.Generator, trial: int) -> np.ndarray:
    nx, ny = int(rng.integers(1, 60)), int(rng.integers(1, 60))
    if trial % 3 == 0:  # few levels: ties in every window
        return (rng.integers(0, 4, (nx, ny)) * 0.01).astype(np.float32)
    image = (rng.standard_normal((nx, ny)) * 0.01 + 1.5).astype(np.float32)
    if trial % 3 == 1:  # missing pixels far off, an infinity
        image[rng.random((nx, ny)) < 0.1] = np.float32(1e6)
        image.flat[int(rng.integers(0, image.size))] = np.inf
    return image


@pytest.mark.parametrize("tolerance", [0.0, 0.005, 0.05])
def test_the_columns_mask_is_the_networks(tolerance: float) -> None:
    rng = np.random.default_rng(0)
    for trial in range(200):
        image = _image(rng, trial)
        valid = rng.random(image.shape) < 0.9
        fast = segmentation_fast.median_keep(image, valid, tolerance)
        assert np.array_equal(fast, _network(image, valid, tolerance)), trial
        assert np.array_equal(fast, _numpy(image, valid, tolerance)), trial


def test_a_nan_is_left_to_the_network() -> None:
    rng = np.random.default_rng(1)
    for trial in range(40):
        image = _image(rng, 1 + 3 * trial)
        image.flat[rng.integers(0, image.size, 1 + trial % 3)] = np.nan
        valid = rng.random(image.shape) < 0.9
        fast = segmentation_fast.median_keep(image, valid, 0.005)
        assert np.array_equal(fast, _network(image, valid, 0.005)), trial
        assert np.array_equal(fast, _numpy(image, valid, 0.005)), trial
