"""What a job reports agrees with its words (issue 27's honesty rule): a failed job whose verdict
found its scans too few to say how close reports no bound figure (an outside tester's
``octservo demo --random-artefacts 30 --seed 5 --preset half --strategy fast``, test 14: a
branch under a nearly level coverslip failed "1 scans on the reference's grid to bound it:
too few to say how close", truly 77 µm off, its ``bound95`` ±9.8 µm). The verdict carries
that as a flag (``settle.Ended.unbounded``, through ``JobEnds`` to ``run_result``), not as a
phrase the result looks for in the words: words that change (or quote another run's) do not
change what is reported."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
from kits.records_kit import still_record

from server.servo.bound import EndBound
from server.servo.followup import Followup, run_result
from server.servo.params import JobState
from server.servo.settle import MIN_SCANS, end_verdict, too_few

_STD = np.array([0.0003, 0.0003, 0.0003, 0.01, 0.01, 0.01])
_TOL = (0.005, 0.05)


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


def _ended(run: Any, state: JobState, reason: str, *, unbounded: bool = False) -> Any:
    clock = SimpleNamespace(now_s=lambda: 0.0)
    return run_result(
        cast(Any, run),
        Followup(state, reason),
        clock=cast(Any, clock),
        method="pca+icp",
        unbounded=unbounded,
    )


def _bound(n: int) -> EndBound:
    return EndBound(
        estimate=np.zeros(6),
        bound_t_mm=0.02,
        bound_r_deg=0.2,
        radius_t_mm=0.02,
        radius_r_deg=0.2,
        n_scans=n,
    )


def test_a_stall_on_too_few_scans_fails_unbounded_and_on_enough_does_not() -> None:
    few = end_verdict(
        "stalled", "8 scans without 2 in a row", bound=_bound(1), tol=_TOL, method="pca+icp"
    )
    assert few.state == JobState.FAILED and few.unbounded
    assert "too few to say how close" in few.why  # the words say so too
    assert end_verdict("stalled", "8 scans", bound=None, tol=_TOL, method="pca+icp").unbounded
    # Enough scans, a bound beyond 10x: failed, its bound quoted and reported.
    wide = EndBound(
        estimate=np.zeros(6),
        bound_t_mm=0.09,
        bound_r_deg=0.9,
        radius_t_mm=0.09,
        radius_r_deg=0.9,
        n_scans=MIN_SCANS,
    )
    quoted = end_verdict("stalled", "8 scans", bound=wide, tol=_TOL, method="pca+icp")
    assert quoted.state == JobState.FAILED and not quoted.unbounded
    assert not too_few(wide) and too_few(_bound(MIN_SCANS - 1))


def test_an_unvouched_converged_on_too_few_scans_fails_unbounded() -> None:
    ended = end_verdict(
        "converged", "2 consecutive scans", bound=_bound(2), tol=_TOL, method="pca+icp"
    )
    assert ended.state == JobState.FAILED and ended.unbounded


def test_a_failed_job_whose_verdict_found_too_few_reports_no_bound() -> None:
    # the flag, not the words: the same words without it keep the bound, other words with
    # it drop it (the old result looked for "too few to say how close" in the reason)
    words = "8 scans without 2 in a row within the tolerance (1 scans on the reference's grid)"
    assert _ended(_run(1), JobState.FAILED, words, unbounded=True).bound is None
    quoting = "not converged after 100 iterations (an earlier run: too few to say how close)"
    assert _ended(_run(1), JobState.FAILED, quoting).bound is not None


def test_a_job_whose_words_quote_its_bound_still_reports_it() -> None:
    run = _run(1)
    assert _ended(run, JobState.FAILED, "not converged after 100 iterations").bound is not None
    assert _ended(_run(2), JobState.CONVERGED, "2 consecutive scans").bound is not None
    # a converged job is never disowned
    assert _ended(_run(2), JobState.CONVERGED, "2 scans", unbounded=True).bound is not None
