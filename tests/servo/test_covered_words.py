"""A cover seen over the sample explains what the scans miss or dim: a verdict does not call it
a change of the sample, nor blame the scanner's focus (the artefacts set's test 7, the fly
under 2 mm of liquid none was at its reference: ``settled`` "… but its change leaves the
rotation defined only to ±0.20° …; the sample changed since its reference (… 16 % of the
reference's surface is not found again)", truly 1.4 µm and 0.006° off with nothing changed;
its test 5, the ant under a coverslip resting on it: "far dimmer …; check the scanner's focus
and light source", truly 0.016° off)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.estimation.artefacts import ArtefactReport, Interface, InterfaceKind
from server.estimation.estimator import PoseEstimate
from server.estimation.quality import PoseQuality
from server.servo.bound import EndBound
from server.servo.covered import cover_name, cover_over, hidden_words
from server.servo.dim import Dimness
from server.servo.ending import (
    HIDDEN_CAUSE,
    HIDDEN_UNDEFINED_DEG,
    change_said,
    defined_rotation_deg,
)
from server.servo.params import JobState
from server.servo.settle import end_verdict


def _quality(**extra: Any) -> PoseQuality:
    return PoseQuality(
        n_points=1200,
        eigenvalues_mm2=np.ones(3),
        eigen_ratios=np.ones(2),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.005,
        **{"matched_reference_fraction": 0.84, "changed": True, **extra},
    )


def _estimate(quality: PoseQuality, *kinds: InterfaceKind) -> PoseEstimate:
    interfaces = tuple(Interface(kind=k, depth_mm=0.9, tilt_deg=0.3, share=1.0) for k in kinds)
    report = ArtefactReport(interfaces=interfaces) if kinds else None
    return PoseEstimate(np.eye(4), quality, np.zeros((0, 3)), "pca+icp", {}, artefacts=report)


def test_what_a_liquid_hides_is_not_called_a_change_of_the_sample() -> None:
    # As test 7's last scan read it: 16 % unmatched, its size and surface as the reference's,
    # a width the view cannot tell (no reading of a change).
    q = _quality(scale_held="the view cannot tell the width (e2) change")
    said = change_said(_estimate(q, "liquid"), dim=None) or ""
    assert "the sample changed since its reference" not in said, said
    assert "16 % of the reference's surface is not found again beneath the liquid's" in said
    assert "no sign that the sample changed" in said
    # ... and a coverslip's the same, named as such
    said = change_said(_estimate(q, "dish", "coverslip"), dim=None) or ""
    assert "beneath the coverslip over the sample" in said, said


@pytest.mark.parametrize(
    "reading",
    [
        {"scale_change_pct": -3.0},  # shrunk
        {"surface_offset_um": 12.0, "surface_offset_std_um": 1.0},  # a layer lost
        {"deformation_um": 5.0},  # deformed
    ],
)
def test_a_change_read_beneath_a_cover_is_still_said(reading: dict[str, float]) -> None:
    said = change_said(_estimate(_quality(**reading), "liquid"), dim=None) or ""
    assert said.startswith("the sample changed since its reference"), said
    assert hidden_words(_estimate(_quality(**reading), "liquid")) is None


def test_without_a_cover_the_unmatched_share_is_a_change_and_a_dim_session_says_none() -> None:
    said = change_said(_estimate(_quality()), dim=None) or ""
    assert said.startswith("the sample changed since its reference"), said
    dim = Dimness(points_ratio=0.4, matched=0.7, what="the last 8 scans are")
    assert change_said(_estimate(_quality(), "liquid"), dim=dim) is None  # the dim words say it
    assert cover_over(_estimate(_quality(), "dish")) is None  # a glass floor covers nothing


def test_a_verdict_left_undefined_by_a_cover_names_the_cover_not_a_change() -> None:
    # Test 7's end at the full preset: within 5 µm and 0.05° two in a row, its bound ±0.31°.
    bound = EndBound(
        estimate=np.array([0.001, -0.0015, -0.001, 0.0, 0.0, 0.005]),
        bound_t_mm=0.0076,
        bound_r_deg=0.11 + HIDDEN_UNDEFINED_DEG,
        radius_t_mm=0.003,
        radius_r_deg=0.05,
        n_scans=4,
    )
    ended = end_verdict(
        "converged",
        "2 consecutive scans within 5 µm and 0.05°",
        bound=bound,
        tol=(0.005, 0.05),
        method="pca+icp",
        defined_deg=HIDDEN_UNDEFINED_DEG,
        cause=HIDDEN_CAUSE,
    )
    state, why = ended.state, ended.why
    assert state == JobState.SETTLED, why
    assert "the surface the cover hides leaves the rotation defined only to ±0.20°" in why
    assert "its change" not in why, why


def test_scans_dimmed_beneath_a_cover_blame_the_cover_not_the_scanner() -> None:
    plain = Dimness(points_ratio=0.53, matched=0.86, what="the last 8 scans are")
    assert "focus and light source" in plain.remedy()
    under = Dimness(
        points_ratio=0.53, matched=0.86, what="the last 8 scans are", cover=cover_name("coverslip")
    )
    assert "beneath the coverslip over the sample" in under.words()
    assert "focus and light source" not in under.remedy()
    assert under.remedy().startswith("lift it off the sample"), under.remedy()
    liquid = Dimness(
        points_ratio=0.53, matched=0.86, what="the last scan is", cover=cover_name("liquid")
    )
    assert liquid.remedy().startswith("lower the liquid"), liquid.remedy()


def test_a_coverslip_tilted_out_of_view_is_still_the_cover_over_the_sample() -> None:
    # Test 5 after its tilt: no face shows, its 80 µm delay taken off (``unseen_layer_um``),
    # 38 % of the ant not found again.
    q = _quality(matched_reference_fraction=0.625, unseen_layer_um=79.6)
    estimate = _estimate(q)
    assert cover_over(estimate) == "coverslip"
    said = change_said(estimate, dim=None) or ""
    assert "38 % of the reference's surface is not found again beneath the coverslip" in said
    assert defined_rotation_deg(estimate) == HIDDEN_UNDEFINED_DEG
