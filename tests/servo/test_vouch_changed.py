"""A changed sample's converged verdict is vouched for by its whole bound, the reference's
shared draw in it (combined test 1 at half, fixed compute charge: cut, shrunk and
flattened, ±0.275° without the draw vouched a 0.1° verdict truly 0.345° off, a false
converged; the whole ±0.361° held)."""

from __future__ import annotations

import numpy as np

from server.servo.bound import EndBound
from server.servo.params import JobState
from server.servo.settle import end_verdict, vouches

TOL = (0.010, 0.1)  # mm, deg: the combined set's


def _bound() -> EndBound:
    """That trial's end: a judged ±0.275°, ±0.361° with the reference's draw."""
    return EndBound(
        estimate=np.array([0.002, -0.003, 0.005, 0.003, 0.010, -0.069]),
        bound_t_mm=0.0137,
        bound_r_deg=0.361,
        radius_t_mm=0.004,
        radius_r_deg=0.2,
        n_scans=6,
        reference_t_mm=0.002,
        reference_r_deg=0.086,
    )


def test_an_unchanged_sample_is_weighed_without_the_shared_draw() -> None:
    assert vouches(_bound(), tol=TOL)


def test_a_changed_sample_is_weighed_on_its_whole_bound() -> None:
    assert not vouches(_bound(), tol=TOL, changed=True)
    ended = end_verdict(
        "converged", "4 scans within", bound=_bound(), tol=TOL, method="pca+icp", changed=True
    )
    state, why = ended.state, ended.why
    assert state != JobState.CONVERGED, why
    assert "0.36°" in why
