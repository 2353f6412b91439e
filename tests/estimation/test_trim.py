"""The scale fits' shared passes (``fast.trim``) against the numpy the oracles do
(``icp_scale._equations``): the matches' residuals, the trimming within 3 robust sigmas, the
Tukey weights and their centroid; few kept (under 10): no weights, a zero centroid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.estimation.fast import trim

pytestmark = pytest.mark.skipif(not trim.available, reason="numba is not installed")


@pytest.mark.parametrize("m", [5, 12, 400])
def test_the_shared_passes_are_numpys(m: int) -> None:
    rng = np.random.default_rng(m)
    Y, Q = rng.normal(size=(m, 3)), rng.normal(size=(50, 3))
    N = rng.normal(size=(50, 3))
    N /= np.linalg.norm(N, axis=1)[:, None]
    d = np.where(rng.random(m) < 0.2, np.inf, rng.random(m))
    j = rng.integers(0, 50, m)
    near, cnt, r = trim.matches(Y, d, j, Q, N, 0.01)
    expect = np.flatnonzero(np.isfinite(d))
    assert cnt == len(expect) and np.array_equal(near[:cnt], expect)
    r_np = np.einsum("ij,ij->i", Y[expect] - Q[j[expect]], N[j[expect]]) + 0.01
    np.testing.assert_allclose(r, r_np, rtol=0, atol=1e-15)
    np.testing.assert_allclose(trim.centroid(Y, near, cnt), Y[expect].mean(axis=0), atol=1e-15)
    kept, rk, w, nk, rmse, c = trim.trimmed(Y, near, r, cnt, 3.0, 0.002)
    sigma = max(1.4826 * float(np.median(np.abs(r))), 0.002)
    ok = np.abs(r) <= 3.0 * sigma
    assert nk == int(ok.sum()) and np.array_equal(kept[:nk], expect[ok])
    assert np.array_equal(rk[:nk], r[ok])
    assert math.isclose(rmse, float(np.sqrt(np.mean(r[ok] ** 2))), rel_tol=1e-12)
    if nk < 10:
        assert len(w) == 0 and not c.any()
        return
    w_np = (1.0 - (r[ok] / (3.0 * sigma)) ** 2) ** 2
    np.testing.assert_allclose(w, w_np, rtol=1e-12)
    np.testing.assert_allclose(c, (w_np @ Y[expect[ok]]) / w_np.sum(), rtol=1e-12)
