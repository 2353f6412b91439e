"""What a job reports agrees with its words (issue 27's honesty rule): a failed job whose words
say its scans were too few to say how close reports no bound figure (an outside tester's
``octservo demo --random-artefacts 30 --seed 5 --preset half --strategy fast``, test 14: a
branch under a nearly level coverslip failed "1 scans on the reference's grid to bound it:
too few to say how close", truly 77 µm off, its ``bound95`` ±9.8 µm)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
from kits.records_kit import still_record

from server.servo.followup import Followup, run_result
from server.servo.params import JobState
from server.servo.settle import TOO_FEW, unsettled

_STD = np.array([0.0003, 0.0003, 0.0003, 0.01, 0.01, 0.01])


def _run(n: int) -> Any:
    records = [still_record(i, np.full(6, 0.001), pose_std=_STD) for i in range(n)]
    return SimpleNamespace(
        records=records,
        estimate=None,
        bound=None,
        limiter=SimpleNamespace(dt_s=0.1),
        own_pattern=SimpleNamespace(name="half", voxel_size_um=(40.0, 40.0, 3.5)),
        tracker=SimpleNamespace(tol_t_mm=0.005, tol_r_deg=0.05),
        reference_points=None,
        reference_model=None,
        last_error=None,
        t0_s=0.0,
        rig_t0_s=0.0,
    )


def _ended(run: Any, state: JobState, reason: str) -> Any:
    clock = SimpleNamespace(now_s=lambda: 0.0)
    return run_result(
        cast(Any, run), Followup(state, reason), clock=cast(Any, clock), method="pca+icp"
    )


def test_a_failed_job_that_says_too_few_reports_no_bound() -> None:
    run = _run(1)
    why = f"8 scans without 2 in a row within the tolerance ({unsettled(None, tol=(0.005, 0.05))})"
    assert TOO_FEW in why
    assert _ended(run, JobState.FAILED, why).bound is None


def test_a_job_whose_words_quote_its_bound_still_reports_it() -> None:
    run = _run(1)
    assert _ended(run, JobState.FAILED, "not converged after 100 iterations").bound is not None
    assert _ended(_run(2), JobState.CONVERGED, "2 consecutive scans").bound is not None
