"""The 2-D steps after the surface pass (issue 27): each fast version against the plain code
it replaced, kept as its oracle (``test_speed_oracles`` holds the scenes' whole readings)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from server.estimation import plate_motion, platform_shift
from server.estimation.fast import levels as levels_fast


def _heights(seed: int) -> np.ndarray:
    """Heights about one to three flat levels (a plate, a strip of tape), some rounded to
    land on the histogram's edges and tie, some spread like the sample's foot or dust."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(8, 4000))
    lv = rng.uniform(-0.03, 0.08, int(rng.integers(1, 4)))
    h = lv[rng.integers(0, len(lv), n)] + rng.normal(0.0, rng.uniform(1e-4, 3e-3), n)
    if seed % 3 == 0:
        h = np.round(h, 4)
    if seed % 7 == 0:
        h[: n // 3] = rng.uniform(-0.04, 0.1, n // 3)
    return h


@pytest.mark.parametrize("block", range(4))
def test_the_plate_levels_are_the_plain_ones_to_the_bit(block: int) -> None:
    for seed in range(250 * block, 250 * (block + 1)):
        h = _heights(seed)
        edges = np.arange(h.min(), h.max() + plate_motion._BIN_MM, plate_motion._BIN_MM)
        counts = levels_fast.histogram(h, edges, plate_motion._BIN_MM)
        assert np.array_equal(counts, np.histogram(h, bins=edges)[0]), seed
        plain = plate_motion._levels(h, plain=True)
        fast = plate_motion._levels(h, plain=False)
        assert (plain is None) == (fast is None), seed
        if plain is not None and fast is not None:
            assert np.array_equal(plain, fast, equal_nan=True), seed


@pytest.mark.parametrize("spread_mm", [0.0, 1e-27, 0.0019])
def test_heights_within_one_bin_give_no_bin_as_numpy_does(spread_mm: float) -> None:
    # A plate lying exactly on its plane (a coverslip-only volume: heights ~1e-28 mm) leaves
    # one edge and no bin; the kernel once counted such a height in bin -1, before its
    # array, and the heap's corruption aborted a later run (caught with NUMBA_BOUNDSCHECK=1).
    h = np.linspace(-spread_mm / 2, spread_mm / 2, 11200) + 7.57e-28
    edges = np.arange(h.min(), h.max() + plate_motion._BIN_MM, plate_motion._BIN_MM)
    counts = levels_fast.histogram(h, edges, plate_motion._BIN_MM)
    assert np.array_equal(counts, np.histogram(h, bins=edges)[0])
    plain = plate_motion._levels(h, plain=True)
    fast = plate_motion._levels(h, plain=False)
    assert (plain is None) == (fast is None)
    if plain is not None and fast is not None:
        assert np.array_equal(plain, fast, equal_nan=True)


def test_a_levels_median_is_numpys_for_odd_and_even_counts() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 5, 100, 101, 4096, 4097):
        for spread in (1e-6, 4e-4, 0.0):  # a bucket holding all of them, ties
            h = 0.01 + rng.normal(0.0, spread, n) if spread else np.full(n, 0.01)
            edges = np.array([0.01 - 0.001, 0.01 + 0.001])
            out, done = levels_fast.assign(h, edges, np.array([n]), 0.5, 0.004)
            assert done == n
            assert out[0] == np.median(h), (n, spread)


def test_the_deepest_plate_by_sums_is_lstsqs_to_float_rounding() -> None:
    rng = np.random.default_rng(5)
    for _ in range(60):
        n = int(rng.integers(platform_shift._MIN_POINTS, 9000))
        xy = rng.uniform(-5.0, 5.0, (n, 2)) + rng.uniform(-3.0, 3.0, 2)
        z = 2.5 + 0.02 * xy[:, 0] - 0.03 * xy[:, 1] + rng.normal(0.0, 0.001, n)
        tape = rng.random(n) < rng.uniform(0.0, 0.4)  # 60 µm proud, toward the scanner
        P = np.column_stack([xy, z - 0.06 * tape])
        plain = platform_shift._deepest(P, plain=True)
        fast = platform_shift._deepest(P)
        assert plain is not None and fast is not None
        np.testing.assert_allclose(fast.normal, plain.normal, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(fast.point_mm, plain.point_mm, rtol=0.0, atol=1e-12)


def test_no_level_kernel_indexes_outside_its_arrays(tmp_path: Path) -> None:
    # numba checks no bounds: a write outside an array corrupts the heap silently (a later
    # free aborts the process). Compiled with NUMBA_BOUNDSCHECK=1 in a process of its own,
    # an index out of bounds raises instead: the one-bin heights and a few random sets.
    code = textwrap.dedent(
        """
        import numpy as np
        from server.estimation import plate_motion
        rng = np.random.default_rng(0)
        sets = [np.full(11200, 7.57e-28), np.linspace(0.0, 0.0019, 500)]
        sets += [rng.normal(0.0, 1e-3, int(rng.integers(8, 3000))) for _ in range(20)]
        for h in sets:
            plate_motion._levels(h, plain=False)
        """
    )
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    run = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-2000:]
