"""A held roll's variance in the end bound (issue 24's cores): a core lying with its axis
across x and y has its loosely held roll's variance in both θu_x and θu_y; the per-axis std
spread it over the tilt beside the roll, which the shape tells well (the domain run's cores
settled at ±0.15-0.47° while truly 0.03-0.1° off). Carried with each scan's whole
covariance through the hold, only what the shape tells is left; the held roll's own bias
(``HELD_ROLL_BIAS_DEG``) still comes on top."""

from __future__ import annotations

import numpy as np
from kits.records_kit import still_record

from server.estimation.free_reading import FreeReading
from server.estimation.observability import FreeDof, Observability
from server.servo.records import IterationRecord
from server.servo.trace_bound import HELD_ROLL_BIAS_DEG, UNSEEN_BIAS, records_bound

AXIS = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)  # a lying core's axis, 45° in the plane
ROLL_STD_DEG, TILT_STD_DEG = 0.8, 0.01


def _free() -> FreeReading:
    dof = FreeDof(
        direction=np.concatenate([np.zeros(3), AXIS]),
        ratio=0.001,
        rotation=True,
        axis=AXIS,
        point_mm=np.zeros(3),
        sample_axis=0,
    )
    obs = Observability(
        ratios=np.array([0.001, 0.1, 0.2, 0.5, 0.8, 1.0]), length_mm=1.0, free=(dof,)
    )
    return FreeReading(
        observability=obs, sizes=np.zeros(1), widths=np.array([180.0]), resolved=(False,)
    )


def _records(n: int, *, with_cov: bool) -> list[IterationRecord]:
    rng = np.random.default_rng(3)
    C = np.diag([1e-6] * 3 + [TILT_STD_DEG**2] * 3)
    C[3:, 3:] += (ROLL_STD_DEG**2 - TILT_STD_DEG**2) * np.outer(AXIS, AXIS)
    out = []
    for i in range(n):
        error = np.concatenate([1e-3 * rng.normal(size=3), TILT_STD_DEG * rng.normal(size=3)])
        error[3:] += ROLL_STD_DEG * rng.normal() * AXIS  # where the roll lies, the hold looks past
        out.append(
            still_record(i, error, pose_std=np.sqrt(np.diag(C)), pose_cov=C if with_cov else None)
        )
    return out


def test_a_held_roll_leaves_the_tilt_beside_it_to_what_the_shape_tells() -> None:
    kwargs = {"dt_s": 0.1, "own_pattern": "half", "free": _free(), "tol": (0.005, 0.05)}
    whole = records_bound(_records(4, with_cov=True), **kwargs)
    spread = records_bound(_records(4, with_cov=False), **kwargs)
    assert whole is not None and spread is not None
    floor = UNSEEN_BIAS["pca+icp"][1] + sum(HELD_ROLL_BIAS_DEG)
    # the tilt's own 0.01° (k² = 6 on few scans: a few times it) over the biases ...
    assert whole.bound_r_deg - floor < 0.1
    # ... where the per-axis std put half the roll's 0.8° into the tilt beside it
    assert spread.bound_r_deg - floor > 0.5
