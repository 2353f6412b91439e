"""A converged verdict its own change reading cannot define (issue 24, point 3): where the
sample's size changed unevenly, the rigid fit of all its material turns with its unseen
underside, so a job whose estimates met a rotation tolerance tighter than that ends
``settled`` with a bound that carries it, never ``converged``."""

from __future__ import annotations

import numpy as np

from server.servo.bound import EndBound
from server.servo.params import JobState
from server.servo.settle import end_verdict

TOL = (0.010, 0.1)


def _bound(
    *, t_mm: float = 0.006, r_deg: float = 0.08, n: int = 3, changing: str | None = None
) -> EndBound:
    return EndBound(
        estimate=np.array([0.002, 0.0, 0.001, 0.02, -0.03, 0.0]),
        bound_t_mm=t_mm,
        bound_r_deg=r_deg,
        radius_t_mm=0.004,
        radius_r_deg=0.05,
        n_scans=n,
        changing=changing,
    )


def test_a_converged_whose_rotation_its_change_cannot_define_ends_settled() -> None:
    # Three scans only (a converged of 2 in a row): still a bound to settle on.
    ended = end_verdict(
        "converged",
        "2 in a row",
        bound=_bound(r_deg=0.6),
        tol=TOL,
        method="pca+icp",
        defined_deg=0.42,
    )
    state, why = ended.state, ended.why  # fmt: skip
    assert state == JobState.SETTLED, why
    assert "±0.60°" in why and "defined only to ±0.42°" in why


def test_a_rotation_defined_within_the_tolerance_still_converges() -> None:
    ended = end_verdict(
        "converged", "2 in a row", bound=_bound(), tol=TOL, method="pca+icp", defined_deg=0.05
    )
    state, why = ended.state, ended.why
    assert state == JobState.CONVERGED and why == "2 in a row"


def test_without_a_bound_to_settle_on_it_fails_in_words() -> None:
    for bound in (None, _bound(r_deg=1.5), _bound(n=6, changing="the last 6 scans drifted")):
        ended = end_verdict(
            "converged", "2 in a row", bound=bound, tol=TOL, method="pca+icp", defined_deg=0.3
        )
        state, why = ended.state, ended.why
        assert state == JobState.FAILED, why
        assert "defined only to ±0.30°" in why


def test_a_deformed_sample_settles_with_its_translation_and_rotation_carried() -> None:
    # issue 23: a deformed fly's bound carries ±50 µm and ±0.9° beyond its scatter's.
    bound = _bound(t_mm=0.060, r_deg=1.2)
    ended = end_verdict(
        "converged",
        "2 in a row",
        bound=bound,
        tol=TOL,
        method="pca+icp",
        defined_deg=0.9,
        defined_mm=0.05,
    )
    state, why = ended.state, ended.why  # fmt: skip
    assert state == JobState.SETTLED, why
    assert "±1.20°" in why and "±60 µm" in why and "±50 µm and ±0.90°" in why


def test_a_deformed_samples_drift_within_what_its_bound_carries_still_settles() -> None:
    # The deformed fly's last 6 scans drifted 0.037° (beyond their scatter, within the
    # tolerance its last two met): its bound carries ±50 µm and ±0.9° beyond that.
    bound = _bound(
        t_mm=0.060,
        r_deg=1.2,
        n=6,
        changing="the last 6 scans were still changing (θu_y moved +0.037°)",
    )
    ended = end_verdict(
        "converged",
        "2 in a row",
        bound=bound,
        tol=TOL,
        method="pca+icp",
        defined_deg=0.9,
        defined_mm=0.05,
    )
    state, why = ended.state, ended.why  # fmt: skip
    assert state == JobState.SETTLED, why
    # An uneven size change's turn alone (no translation carried) still needs a still bound.
    ended = end_verdict(
        "converged", "2 in a row", bound=bound, tol=TOL, method="pca+icp", defined_deg=0.9
    )
    state, why = ended.state, ended.why
    assert state == JobState.FAILED and "still changing" in why


def test_a_bound_too_wide_to_settle_on_is_quoted_not_denied() -> None:
    """A failure whose bound is reported (``bound95``) says it is too wide, with its figure,
    not that its scans gave none (an outside tester's square slab under a coverslip: failed
    "its last scans give no bound to settle on" beside a reported ±20.6 µm and ±0.84°)."""
    ended = end_verdict(
        "converged",
        "2 in a row",
        bound=_bound(r_deg=1.5),
        tol=TOL,
        method="pca+icp",
        defined_deg=0.3,
    )
    state, why = ended.state, ended.why  # fmt: skip
    assert state == JobState.FAILED, why
    assert "no bound" not in why and "±1.50° and ±6 µm" in why and "too wide" in why
