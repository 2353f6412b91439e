"""Loop records for the bound's tests: scans that commanded no motion, each with its error."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from server.servo.records import IterationRecord


def still_record(i: int, error: npt.ArrayLike, **extra: Any) -> IterationRecord:
    """Iteration ``i`` of a run at rest (no step, 0.1 s of compute and 0.5 s of rig time an
    iteration) whose estimate read ``error`` (6,: mm, deg); ``extra``: further fields (the
    estimate's ``pose_std``, ``pose_cov``)."""
    return IterationRecord(
        iteration=i,
        time_s=0.1 * i,
        rig_time_s=0.5 * i,
        T_oct_sample=np.eye(4),
        error=np.asarray(error, dtype=np.float64),
        v_c=np.zeros(6),
        sample_twist=np.zeros(6),
        move_translation_mm=np.zeros(3),
        move_rotation_deg=np.zeros(3),
        step_scale=1.0,
        robot_q=np.zeros(6),
        n_points=1000,
        touches_fov_border=False,
        timings_s={},
        **extra,
    )
