"""The B-scan steps of ``fast.steps`` against ``motion``'s numpy code, to the bit (issue 27)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from server.estimation import implementation, motion
from server.estimation.fast import steps as steps_fast
from server.estimation.surface import SurfaceMap

pytestmark = pytest.mark.skipif(not steps_fast.available, reason="numba missing")


def _surface(seed: int, shape: tuple[int, int] = (400, 450)) -> SurfaceMap:
    """A tilted platform with a sample's bump, B-scan motion, speckle and holes, and steps
    at the thresholds (``STEP_MAX_MM``, ``_REFINE_MM``) to fall either side of."""
    rng = np.random.default_rng(seed)
    nx, ny = shape
    x, y = np.meshgrid(np.arange(nx) * 0.01, np.arange(ny) * 0.01, indexing="ij")
    depth = 1.5 + 0.02 * x - 0.01 * y + 1e-3 * rng.standard_normal(ny)[None, :]
    bump = (x - 2.0) ** 2 + (y - 2.2) ** 2 < 1.0
    depth = np.where(bump, depth - 0.4 * np.cos(x - 2.0), depth)
    depth += 3e-4 * rng.standard_normal(shape)
    jumps = rng.random(shape) < 0.02  # steps exactly at the threshold, either side of it
    depth[jumps] += rng.choice([0.1, -0.1, 0.0999, 0.1001], size=int(jumps.sum()))
    k = np.where(rng.random(shape) < 0.1, -1, 100).astype(np.int32)
    depth = np.where(k >= 0, depth, np.nan)
    return SurfaceMap(
        depth_mm=depth,
        intensity=np.zeros(shape, np.uint16),
        k_index=k,
        voxel_size_um=(10.0, 10.0, 3.0),
        n_depth=1024,
    )


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("shape", [(400, 450), (101, 40), (7, 20)])
def test_bscan_steps_are_numpys(seed: int, shape: tuple[int, int]) -> None:
    surface = _surface(seed, shape)
    step = max(1, shape[0] // motion._ROWS)
    plain_steps, plain_counts = motion._steps(surface, step)
    fast_steps, fast_counts = steps_fast.bscan_steps(
        surface.depth_mm,
        surface.k_index,
        step=step,
        max_step_mm=motion.STEP_MAX_MM,
        refine_mm=motion._REFINE_MM,
    )
    assert fast_steps.dtype == plain_steps.dtype
    assert np.array_equal(fast_steps, plain_steps)
    assert np.array_equal(fast_counts, plain_counts)


@pytest.mark.parametrize("seed", range(3))
def test_offsets_the_same_either_way(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    surface = _surface(seed)
    moved = dataclasses.replace(
        surface, depth_mm=surface.depth_mm + 0.002 * np.sin(np.arange(450))[None, :]
    )
    for s in (surface, moved):
        fast = motion.offsets_um(s)
        monkeypatch.setattr(implementation, "SEGMENTATION", "plain")
        plain = motion.offsets_um(s)
        monkeypatch.setattr(implementation, "SEGMENTATION", "fast")
        assert fast is not None and plain is not None
        assert np.array_equal(fast, plain)
