"""A cover looked beneath that hid part of the reference's surface (artefacts test 7: the fly
piercing a liquid tilted 0.5°, 22 % of it not found again, its estimates within 0.03° while
truly 0.18° off about z) leaves the rotation defined only to ``HIDDEN_UNDEFINED_DEG``: a
converged at a tighter tolerance ends ``settled`` with a bound that carries it."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.estimation.artefacts import ArtefactReport, Interface
from server.estimation.estimate_quality import no_pose
from server.estimation.estimator import PoseEstimate
from server.servo.bound import EndBound
from server.servo.ending import HIDDEN_UNDEFINED_DEG, defined_rotation_deg
from server.servo.params import JobState
from server.servo.settle import end_verdict

TOL = (0.005, 0.05)
LIQUID = Interface(
    kind="liquid", depth_mm=1.0, tilt_deg=0.5, share=0.6, refractive_index=1.33, corrected=True
)


def _estimate(*, matched: float, interfaces: tuple[Interface, ...]) -> PoseEstimate:
    _T, quality = no_pose(np.zeros((0, 3)), touches_fov_border=False)
    quality = dataclasses.replace(
        quality, matched_reference_fraction=matched, changed=matched < 0.9
    )
    report = ArtefactReport(interfaces=interfaces)
    return PoseEstimate(np.eye(4), quality, np.zeros((0, 3)), "pca+icp", {}, artefacts=report)


def test_a_liquid_that_hid_part_of_the_reference_leaves_the_rotation_undefined() -> None:
    assert defined_rotation_deg(_estimate(matched=0.78, interfaces=(LIQUID,))) == (
        HIDDEN_UNDEFINED_DEG
    )
    coverslip = dataclasses.replace(LIQUID, kind="coverslip", refractive_index=1.52)
    assert defined_rotation_deg(_estimate(matched=0.81, interfaces=(coverslip,))) == (
        HIDDEN_UNDEFINED_DEG
    )


def test_all_of_it_seen_or_no_cover_defines_it_as_before() -> None:
    assert defined_rotation_deg(_estimate(matched=0.97, interfaces=(LIQUID,))) == 0.0
    assert defined_rotation_deg(_estimate(matched=0.78, interfaces=())) == 0.0
    dish = dataclasses.replace(LIQUID, kind="dish", refractive_index=None)
    assert defined_rotation_deg(_estimate(matched=0.78, interfaces=(dish,))) == 0.0


def test_the_trials_converged_ends_settled_with_a_bound_that_carries_it() -> None:
    # Test 7's last scans: within 5 µm and 0.05° three in a row, their bound ±6.2 µm and
    # ±0.147° without the hidden part (truly 4.2 µm and 0.182° off: broken).
    bound = EndBound(
        estimate=np.array([0.001, -0.0015, 0.0, 0.0, 0.024, 0.021]),
        bound_t_mm=0.0062,
        bound_r_deg=0.147 + HIDDEN_UNDEFINED_DEG,  # ``records_bound`` adds it to the bias
        radius_t_mm=0.003,
        radius_r_deg=0.05,
        n_scans=3,
        changing=None,
    )
    defined = defined_rotation_deg(_estimate(matched=0.78, interfaces=(LIQUID,)))
    ended = end_verdict(
        "converged", "3 in a row", bound=bound, tol=TOL, method="pca+icp", defined_deg=defined
    )
    state, why = ended.state, ended.why
    assert state == JobState.SETTLED, why
    assert bound.bound_r_deg >= 0.182 and "defined only to ±0.20°" in why
