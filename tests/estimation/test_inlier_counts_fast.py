"""``fast.plane.inlier_counts`` (the columns apart, vectorised) against numpy's elementwise
heights of the same operations, to the count, points on the tolerance's edge included."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation.fast import plane as plane_fast

pytestmark = pytest.mark.skipif(not plane_fast.available, reason="numba missing")


def _counts_numpy(P: np.ndarray, nrm: np.ndarray, offset: np.ndarray, tol: float) -> np.ndarray:
    h = P[:, 0:1] * nrm[:, 0] + P[:, 1:2] * nrm[:, 1] + P[:, 2:3] * nrm[:, 2] - offset
    return np.count_nonzero(np.abs(h) <= tol, axis=0)


@pytest.mark.parametrize("seed", range(8))
def test_counts_are_numpys(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 9000)) if seed else 5
    P = rng.standard_normal((n, 3)) * np.array([3.0, 3.0, 0.3]) + np.array([2.0, 2.0, 1.5])
    nrm = rng.standard_normal((48, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    offset = np.einsum("hk,hk->h", nrm, P[rng.integers(0, n, 48)])  # planes through points
    tol = 0.005
    # A quarter of the points moved onto the first plane's band edge: ties to agree on.
    edge = np.arange(n) < n // 4
    heights = P @ nrm[0] - offset[0]
    P[edge, 2] += (tol - heights[edge]) / nrm[0, 2]
    fast = plane_fast.inlier_counts(P, nrm, offset, tol)
    assert np.array_equal(fast, _counts_numpy(P, nrm, offset, tol))
