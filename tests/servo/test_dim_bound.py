"""A job whose scans are far dimmer than its reference's quotes no bound its scans cannot
vouch for, and does not call the surface they miss a change of the sample (an outside
tester's case: the fly put back in a session 18 dB dimmer, its noise floor 6 dB up, at the
half preset, fast, pca+icp, ended ``settled`` "back within ±0.20° and ±5 µm … the sample
changed (31 % … not found again)" while truly 0.40° off)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest

import server.devices.sim.rig_scan as rig_scan
from server.devices.sim.realism import SessionLevels
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation.estimator import PoseEstimate
from server.estimation.quality import PoseQuality
from server.estimation.segmentation import SegmentationParams
from server.servo.dim import (
    DIM_DENSITY,
    VERDICT_SCANS,
    dim_end,
    dimness,
    scan_dimness,
    unmatched_only,
)
from server.servo.loop import ServoLoop, ServoParams
from server.servo.observe import acquire
from server.servo.params import JobState
from server.servo.session import build_reference
from tests.kits.records_kit import still_record

#: The fly's reference at the half preset keeps 1364 points.
REFERENCE_POINTS = 1364


def _records(n_points: int, matched: float, *, n: int = 6, pattern: str = "half@57,84") -> list:
    return [
        dataclasses.replace(
            still_record(i, np.zeros(6), matched_reference_fraction=matched, pattern=pattern),
            n_points=n_points,
        )
        for i in range(n)
    ]


def test_the_testers_dim_windows_read_dim() -> None:
    # As the tester's run read them: windows keeping ~560 of 1364 points, ~70 % matched.
    dim = dimness(_records(560, 0.70), reference_points=REFERENCE_POINTS, own_pattern="half")
    assert dim is not None and dim.dim and dim.density < DIM_DENSITY
    assert "far dimmer" in dim.words() and "light source" in dim.remedy()


@pytest.mark.parametrize(
    ("n_points", "matched"),
    [
        (1300, 0.99),  # a session within the simulator's ±6 dB: all of it found again
        (1160, 0.98),  # 0.85x its points, the dimmest of those sessions
        (950, 0.70),  # a cut sample: its points lost with the surface it lost
    ],
)
def test_a_usual_session_or_a_cut_sample_is_not_dim(n_points: int, matched: float) -> None:
    dim = dimness(
        _records(n_points, matched), reference_points=REFERENCE_POINTS, own_pattern="half"
    )
    assert dim is not None and not dim.dim


def test_a_verdict_on_a_full_scan_that_is_not_dim_is_not_called_dim() -> None:
    # -15 dB at the half preset: the fast plan's windows keep 0.6x the points, 0.87 of the
    # surface found (density 0.7), its last full scan 1.09x with all of it (truly 0.015° off).
    records = _records(820, 0.87) + _records(1487, 1.0, n=1, pattern="half")
    series = dimness(records, reference_points=REFERENCE_POINTS, own_pattern="half")
    assert series is not None and series.dim  # a bound of these scans is one of dim windows
    verdict = dimness(
        records, reference_points=REFERENCE_POINTS, own_pattern="half", last=VERDICT_SCANS
    )
    assert verdict is not None and not verdict.dim and "last 2 scans" in verdict.words()


def test_coarse_scans_and_unmatched_estimates_are_not_weighed() -> None:
    coarse = _records(170, 0.70, pattern="half/2")  # a quarter of the A-scans: fewer points
    assert dimness(coarse, reference_points=REFERENCE_POINTS, own_pattern="half") is None
    assert dimness(_records(560, 0.7), reference_points=None, own_pattern="half") is None
    pca = _records(560, 0.7)
    pca = [dataclasses.replace(r, matched_reference_fraction=None) for r in pca]  # (pca)
    assert dimness(pca, reference_points=REFERENCE_POINTS, own_pattern="half") is None


def test_a_dim_settled_quotes_no_bound_and_says_what_to_do() -> None:
    dim = dimness(_records(560, 0.70), reference_points=REFERENCE_POINTS, own_pattern="half")
    settled = "back within ±0.20° and ±5 µm (the 95 % bound of the last 4 scans: …)"
    state, why = dim_end(dim, JobState.SETTLED, settled, series="8 scans without 2 in a row")
    assert state == JobState.FAILED
    assert "back within" not in why and "no bound" in why and "take the scans again" in why
    state, why = dim_end(dim, JobState.CONVERGED, "2 scans within", series="")
    assert state == JobState.CONVERGED and "far dimmer" in why  # words, not a refusal
    bright = dimness(_records(1300, 0.99), reference_points=REFERENCE_POINTS, own_pattern="half")
    assert dim_end(bright, JobState.SETTLED, settled, series="") == (JobState.SETTLED, settled)


def _quality(**extra: Any) -> PoseQuality:
    return PoseQuality(
        n_points=560,
        eigenvalues_mm2=np.ones(3),
        eigen_ratios=np.ones(2),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.005,
        **{"matched_reference_fraction": 0.69, "changed": True, **extra},
    )


def test_only_an_unmatched_share_is_what_a_dim_session_explains() -> None:
    assert unmatched_only(_quality())
    assert unmatched_only(_quality(scale_held="the view cannot tell the width (e2) change"))
    assert not unmatched_only(_quality(scale_change_pct=-3.0))
    assert not unmatched_only(_quality(scale_change_axes_pct=(0.2, 0.1, -4.0)))
    assert not unmatched_only(_quality(deformation_um=5.0))
    assert not unmatched_only(_quality(matched_reference_fraction=0.95, changed=False))


def test_a_dim_follow_up_is_named_as_a_reference_is() -> None:
    # The follow-up's kept cloud against the reference's, as ``reference_check`` weighs a
    # new reference against the last: words for the person, not a refusal.
    def scan(n_points: int, matched: float) -> PoseEstimate:
        quality = _quality(matched_reference_fraction=matched)
        return cast(
            PoseEstimate, SimpleNamespace(quality=quality, points_mm=np.zeros((n_points, 3)))
        )

    dim = scan_dimness(scan(560, 0.69), reference_points=REFERENCE_POINTS)
    assert dim is not None and dim.dim and dim.words().startswith("the follow-up scan is far")
    bright = scan_dimness(scan(1400, 1.0), reference_points=REFERENCE_POINTS)
    assert bright is not None and not bright.dim
    assert scan_dimness(scan(560, 0.69), reference_points=None) is None


def _angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_the_testers_dim_session_ends_without_a_false_bound(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The tester's rig (harness: seed 1000, a calibration 1° and 0.2 mm off, rig realism) and
    # its dim session through the simulator's own session draw.
    rig = SimulatedRig(
        preset="half",
        sample="fly",
        seed=1000,
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
    )
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 0.0, 0.0, 5.0])
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    T_ref_true = rig.true_T_oct_sample()
    reference = build_reference(
        scan.volume, method="pca+icp", params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    monkeypatch.setattr(rig_scan, "draw_session", lambda rng, realism: SessionLevels(-18.0, 6.0))
    rig.new_session()
    rig.set_artefacts({})
    rig.place_sample_at_pose([4.4, 4.2, 1.1, 2.0, -1.0, 12.0])
    loop = ServoLoop(
        scanner=rig.scanner,
        hexapod=rig.hexapod,
        T_oct_base_estimate=rig.calibration,
        reference=reference,
        params=ServoParams(
            method="pca+icp",
            lambda_t=3,
            lambda_r=0.52,
            strategy="fast",
            acquire_followup=False,
            max_iterations=100,
        ),
    )
    result = loop.run()
    reason = result.reason or ""
    assert "far dimmer than the reference" in reason, reason
    assert "the sample changed since its reference" not in reason, reason
    assert result.state != JobState.SETTLED and "back within" not in reason, reason
    assert result.bound is None  # none reported either (the job's bound95)
    if result.state == JobState.CONVERGED:  # its scans met the tolerance: it must hold
        assert _angle_deg(T_ref_true, rig.true_T_oct_sample()) < 3 * 0.05
