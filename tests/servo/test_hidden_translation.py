"""A cover that hides part of the reference's surface, found again above ``CHANGED_MIN_MATCHED``
(0.9) but under ``HIDDEN_MIN_MATCHED``, leaves the pose undefined too: the rotation by
``HIDDEN_UNDEFINED_DEG``, the translation by what that turn moves the centroid by over the
cloud's half-length (an outside tester's square slab under a coverslip resting on it, rig,
full preset, fast pca+icp: 90.4-91 % found again, settled truly 8.6 µm and 0.23° off, its
bound ±8.2 µm and ±0.25° not holding)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from server.estimation.artefacts import ArtefactReport, Interface
from server.estimation.estimate_quality import no_pose
from server.estimation.estimator import PoseEstimate
from server.servo.ending import (
    HIDDEN_MIN_MATCHED,
    HIDDEN_UNDEFINED_DEG,
    defined_rotation_deg,
    defined_translation_mm,
)

COVERSLIP = Interface(
    kind="coverslip",
    depth_mm=0.6,
    tilt_deg=2.8,
    share=1.0,
    refractive_index=1.52,
    thickness_mm=0.15,
    corrected=True,
)
#: A square slab's eigenvalues (mm²): 4 mm across, 0.5 mm thick.
SLAB_MM2 = np.array([4.0**2 / 12.0, 3.9**2 / 12.0, 0.5**2 / 12.0])


def _estimate(*, matched: float, interfaces: tuple[Interface, ...] = (COVERSLIP,)) -> PoseEstimate:
    _T, quality = no_pose(np.zeros((0, 3)), touches_fov_border=False)
    quality = dataclasses.replace(
        quality,
        matched_reference_fraction=matched,
        changed=matched < 0.9,
        eigenvalues_mm2=SLAB_MM2,
    )
    report = ArtefactReport(interfaces=interfaces)
    return PoseEstimate(np.eye(4), quality, np.zeros((0, 3)), "pca+icp", {}, artefacts=report)


def test_a_cover_hiding_a_tenth_of_the_slab_leaves_its_pose_undefined() -> None:
    slab = _estimate(matched=0.904)
    assert defined_rotation_deg(slab) == HIDDEN_UNDEFINED_DEG
    lever_mm = math.sqrt(3.0 * SLAB_MM2[0])  # 2 mm: half the slab's width
    expected_mm = math.radians(HIDDEN_UNDEFINED_DEG) * lever_mm
    assert math.isclose(defined_translation_mm(slab), expected_mm)
    assert 0.006 < expected_mm < 0.008  # ~7 µm: the slab's 8.6 µm bias, with its scatter's


def test_all_of_it_found_or_no_cover_over_it_leaves_the_pose_as_the_change_reads() -> None:
    assert HIDDEN_MIN_MATCHED > 0.9
    for estimate in (
        _estimate(matched=0.99),  # the whole surface found again beneath the cover
        _estimate(matched=0.904, interfaces=()),  # no cover over it: nothing hidden
    ):
        assert defined_rotation_deg(estimate) == 0.0
        assert defined_translation_mm(estimate) == 0.0
