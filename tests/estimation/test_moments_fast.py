"""The centroids of ``fast.moments`` against numpy's own reductions, to the bit (issue 27)."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation import pca_support
from server.estimation.fast import moments

pytestmark = pytest.mark.skipif(not moments.available, reason="numba missing")


def _clouds(seed: int) -> list[np.ndarray]:
    """Clouds of many sizes and scales, offsets far from their spread (digits to lose)."""
    rng = np.random.default_rng(seed)
    out = []
    for n in (1, 2, 7, 8, 9, 127, 128, 129, 1000, 5700, 40_000):
        scale = 10.0 ** rng.integers(-3, 4, size=(n, 1))
        out.append(rng.standard_normal((n, 3)) * scale + rng.standard_normal(3) * 100.0)
    return out


def test_mean_rows_is_numpys_to_the_bit() -> None:
    for P in _clouds(0):
        assert np.array_equal(moments.mean_rows(P), P.mean(axis=0))


def test_weighted_sum_rows_is_numpys_to_the_bit() -> None:
    rng = np.random.default_rng(1)
    for P in _clouds(1):
        w = rng.random(len(P)) * (rng.random(len(P)) > 0.3)
        assert np.array_equal(moments.weighted_sum_rows(P, w), (w[:, None] * P).sum(axis=0))


def test_other_layouts_go_to_numpy() -> None:
    P = np.asfortranarray(np.random.default_rng(2).standard_normal((500, 3)))
    assert np.array_equal(moments.mean_rows(P), P.mean(axis=0))
    P32 = P.astype(np.float32)
    assert np.array_equal(moments.mean_rows(P32), P32.mean(axis=0))
    w = np.ones(500)
    assert np.array_equal(moments.weighted_sum_rows(P, w), (w[:, None] * P).sum(axis=0))


def _frame_numpy(P: np.ndarray, w: np.ndarray | None, R_sign: np.ndarray) -> np.ndarray:
    """``pca_support._frame`` as it was, numpy's reductions (the oracle)."""
    if w is None:
        c = P.mean(axis=0)
        Q = P - c
        eigenvalues, V = np.linalg.eigh((Q.T @ Q) / (len(P) - 1))
        V = V[:, np.argsort(eigenvalues)[::-1]]
    else:
        c = (w[:, None] * P).sum(axis=0) / w.sum()
        Q = P - c
        _, V = np.linalg.eigh((Q * w[:, None]).T @ Q / w.sum())
        V = V[:, ::-1].copy()
    for k in range(2):
        if V[:, k] @ R_sign[:, k] < 0:
            V[:, k] *= -1.0
    a, b = V[:, 0], V[:, 1]
    V[:, 2] = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = V, c
    return out


def test_support_frames_are_the_numpy_ones() -> None:
    rng = np.random.default_rng(3)
    for P in _clouds(3)[4:]:
        P = P * np.array([3.0, 1.0, 0.2])  # distinct axes
        w = rng.random(len(P))
        for weights in (None, w):
            assert np.array_equal(
                pca_support._frame(P, weights, np.eye(3)), _frame_numpy(P, weights, np.eye(3))
            )
