"""A window that found no point has no pose (NaN): the law keeps the last pose used for its
record, where θu of the NaN matrix raised LinAlgError and stopped the demo (the ant under a
coverslip tilted 3° by a hand, at the half grid, under load)."""

from __future__ import annotations

import types

import numpy as np

from server.servo.command import law


def test_the_law_of_a_scan_without_a_pose_keeps_the_last_one() -> None:
    quality = types.SimpleNamespace(matched=True, icp_fitness=None, fits_change=False)
    empty = types.SimpleNamespace(T_oct_sample=np.full((4, 4), np.nan), T_oct_pca=None)
    empty.quality = quality
    previous = np.eye(4)
    previous[:3, 3] = [0.01, -0.02, 0.0]
    run = types.SimpleNamespace(plan=None, previous=previous)
    params = types.SimpleNamespace(lambda_t=3.0, lambda_r=0.52)
    aim = law(
        empty,  # type: ignore[arg-type]
        run=run,  # type: ignore[arg-type]
        params=params,  # type: ignore[arg-type]
        T_reference=np.eye(4),
        dt_s=0.1,
        bringing_in=False,
    )
    assert np.array_equal(aim.T_seen, previous)
    assert np.all(np.isfinite(aim.error)) and np.all(np.isfinite(aim.e))
    assert np.allclose(aim.error[:3], [-0.01, 0.02, 0.0])  # reference − the last pose used
