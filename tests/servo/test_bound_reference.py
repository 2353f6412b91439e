"""The reference's own error in a ``pca+icp`` job's bound (issue 23, point 2): every estimate
is taken against one reference scan, so no scatter of the job's scans shows its error and no
number of them averages it away. Measured on the turned set's branch (half preset, fast,
``rig``; test 3): the scans agreed on a roll of 0.003° about its long axis, the DoF with the
largest σ, while the truth was 0.093° off; without the reference's share the bound said
0.080°."""

from __future__ import annotations

import pytest

from server.servo.bound import end_bound
from server.servo.settle import (
    CONVERGED_BOUND_TOLERANCES,
    REFERENCE_SHARE,
    SCATTER_PRIOR,
    UNSEEN_BIAS,
)

# The last 4 scans' estimates of the end (mm x3, deg x3), the steps after each, their σ.
_FINALS = [
    [0.00473, -0.00116, -0.00041, 0.0383, -0.00624, -0.02431],
    [-0.00333, 0.0003, 7e-05, -0.00727, -0.00087, 0.00978],
    [-0.0007, 0.00043, 0.00017, -0.01551, 0.00355, 0.00727],
    [0.0002, 0.00089, -0.00065, -0.00361, -0.00997, -0.00692],
]
_MOVED = [
    [-0.00688, 0.00669, -0.00109, 0.03848, -0.00893, -0.05114],
    [0.00473, -0.00116, -0.00041, 0.0383, -0.00624, -0.02431],
    [0.0007, -0.00043, -0.00017, 0.01551, -0.00355, -0.00727],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
]
_STDS = [
    [0.00078, 0.00041, 0.00032, 0.03779, 0.01089, 0.02203],
    [0.00056, 0.00035, 0.00031, 0.02489, 0.00705, 0.01411],
    [0.0004, 0.00032, 0.0003, 0.0145, 0.00419, 0.00804],
    [0.00039, 0.00032, 0.0003, 0.01361, 0.00386, 0.00746],
]
_TRUE_T_MM, _TRUE_R_DEG = 0.0004, 0.0928
_TOL = (0.005, 0.05)  # the fast strategy's


@pytest.mark.xfail(
    strict=True,
    reason="the reference's own error is not carried (settle.REFERENCE_SHARE): at the paper "
    "strategy's 2 µm / 0.02° it turned a job truly within into `failed` (issue 23)",
)
def test_the_branch_roll_the_scans_agreed_on_lies_within_the_bound() -> None:
    b = end_bound(
        _FINALS,
        moved=_MOVED,
        stds=_STDS,
        bias=UNSEEN_BIAS["pca+icp"],
        reference_share=REFERENCE_SHARE["pca+icp"],
        prior=SCATTER_PRIOR["pca+icp"],
    )
    assert b is not None
    assert b.r_deg < 0.01  # the scans saw nothing of it
    assert b.bound_r_deg >= _TRUE_R_DEG
    assert b.bound_t_mm >= _TRUE_T_MM
    # and still a verdict: the converged, truly within 3x, is vouched for
    assert b.bound_r_deg <= CONVERGED_BOUND_TOLERANCES * _TOL[1]
    assert b.bound_t_mm <= CONVERGED_BOUND_TOLERANCES * _TOL[0]
