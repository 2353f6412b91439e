"""The reference's own error in a ``pca+icp`` job's bound (issue 23, point 2): every estimate
is taken against one reference scan, so no scatter of the job's scans shows its error and no
number of them averages it away. Measured on the turned set's branch (half preset, fast,
``rig``; test 3): the scans agreed on a roll of 0.003° about its long axis, the DoF with the
largest σ, while the truth was 0.093° off; without the reference's share the bound said
0.080°."""

from __future__ import annotations

from server.servo.bound import end_bound
from server.servo.params import JobState
from server.servo.settle import CONVERGED_BOUND_TOLERANCES, end_verdict, vouches
from server.servo.trace_bound import REFERENCE_SHARE, SCATTER_PRIOR, SHARED_DRAW, UNSEEN_BIAS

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


def test_the_branch_roll_the_scans_agreed_on_lies_within_the_bound() -> None:
    b = end_bound(
        _FINALS,
        moved=_MOVED,
        stds=_STDS,
        bias=UNSEEN_BIAS["pca+icp"],
        reference_share=REFERENCE_SHARE["pca+icp"],
        shared_draw="pca+icp" in SHARED_DRAW,
        prior=SCATTER_PRIOR["pca+icp"],
    )
    assert b is not None
    assert b.r_deg < 0.01  # the scans saw nothing of it
    assert b.bound_r_deg >= _TRUE_R_DEG
    assert b.bound_t_mm >= _TRUE_T_MM
    # and still a verdict: the converged, truly within 3x, is vouched for
    assert vouches(b, tol=_TOL)
    assert b.bound_r_deg <= CONVERGED_BOUND_TOLERANCES * _TOL[1]
    assert b.bound_t_mm <= CONVERGED_BOUND_TOLERANCES * _TOL[0]


# The PI emulator's closed loop (tests/devices/test_pi_hexapod.py: the fly, quarter preset, the
# paper strategy's 2 µm / 0.02°), its last 10 scans when it ended: truly 0.3 µm and 0.008° off.
_PI_FINALS = [
    [0.00036, 0.00047, -0.00012, -0.0089, 0.00552, 0.00105],
    [0.00058, 0.00071, 0.00053, 0.00357, 0.00128, -0.03353],
    [0.00045, 0.0003, 0.00018, 0.00049, 0.00233, -0.02461],
    [0.00079, 0.0002, 0.00042, -0.00774, -0.00166, -0.00583],
    [6e-05, 0.00036, 0.00017, -0.01075, 0.0122, 0.00528],
    [-0.0004, 0.00027, 0.00013, -0.00272, 0.00021, -0.00992],
    [0.0, 0.0, 0.0, -0.01109, 0.00255, -0.0154],
    [0.00026, 2e-05, -0.00031, -0.00451, -0.00552, -0.00063],
    [0.00027, 0.00016, -0.00034, -0.00437, -0.00283, 0.00188],
    [-8e-05, -0.00021, -0.00041, -0.00489, 0.00161, 0.00121],
]
_PI_MOVED = [
    [-0.00019, 3e-05, -1e-05, 0.01727, -0.00885, 0.03113],
    [0.00036, 0.00047, -0.00012, 0.01273, -0.00636, 0.02592],
    [0.00058, 0.00071, 0.00053, 0.01115, -0.00503, 0.01561],
    [0.00045, 0.0003, 0.00018, 0.0093, -0.00376, 0.00864],
    [0.00079, 0.0002, 0.00042, 0.00634, -0.00339, 0.00613],
    [6e-05, 0.00036, 0.00017, 0.00338, -0.00069, 0.00599],
    [-0.0004, 0.00027, 0.00013, 0.00232, -0.00053, 0.00323],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
]
_PI_STDS = [
    [0.00041, 0.00037, 0.0003, 0.00957, 0.00684, 0.02977],
    [0.00044, 0.00038, 0.00031, 0.01103, 0.00809, 0.03408],
    [0.00041, 0.00036, 0.0003, 0.00951, 0.00698, 0.02905],
    [0.00042, 0.00037, 0.0003, 0.0101, 0.00732, 0.03108],
    [0.00042, 0.00037, 0.0003, 0.00977, 0.00713, 0.03061],
    [0.00042, 0.00037, 0.0003, 0.01024, 0.00736, 0.03056],
    [0.00041, 0.00036, 0.0003, 0.0092, 0.00676, 0.02759],
    [0.00042, 0.00037, 0.0003, 0.00971, 0.00728, 0.03006],
    [0.00042, 0.00037, 0.0003, 0.00974, 0.00711, 0.02987],
    [0.00042, 0.00037, 0.0003, 0.00965, 0.00708, 0.02964],
]
_PI_TOL = (0.002, 0.02)


def test_the_shared_reference_draw_widens_the_bound_but_fails_no_converged_job() -> None:
    """The reference's error is one draw every scan shares: in the bound, but it does not
    change between scans, so more scans at rest cannot narrow it and it says nothing of a
    drift. Weighed in the verdicts, it put this job's bound at ±0.07° (beyond 3x 0.02°), its
    extra scans could not narrow it, and a 0.4 µm drift then ended it ``failed``."""
    b = end_bound(
        _PI_FINALS,
        moved=_PI_MOVED,
        stds=_PI_STDS,
        bias=UNSEEN_BIAS["pca+icp"],
        reference_share=REFERENCE_SHARE["pca+icp"],
        shared_draw="pca+icp" in SHARED_DRAW,
        prior=SCATTER_PRIOR["pca+icp"],
    )
    assert b is not None
    judged_t_mm, judged_r_deg = b.judged
    # the bound reported carries the shared draw; the verdicts weigh the rest
    assert b.bound_r_deg > judged_r_deg + 0.005 and b.bound_t_mm > judged_t_mm
    assert b.bound_r_deg > CONVERGED_BOUND_TOLERANCES * _PI_TOL[1]
    ended = end_verdict("converged", "met", bound=b, tol=_PI_TOL, method="pca+icp")
    state, why = ended.state, ended.why
    assert state == JobState.CONVERGED, why
    # and a stall on the same series settles (its 0.4 µm change within its own floor)
    ended = end_verdict("stalled", "stopped decreasing", bound=b, tol=_PI_TOL, method="pca+icp")
    state, why = ended.state, ended.why
    assert state == JobState.SETTLED, why
