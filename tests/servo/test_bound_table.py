"""The table's motion a scan's plate showed, in the bound (issue 27's honesty rule): an outside
tester's fly under 3 µm rms of table vibration and 60 µm/min of creep (half preset, fast)
converged on 2-3 scans "within 5 µm and 0.05°" while truly 0.21-0.26° off: each estimate lay
0.04-0.29° off the truth where its residuals' σ said 0.01-0.05°, and the prior's k²σ² on its 4
degrees of freedom gave a bound of ±0.08°, within 3x the tolerance. The plate read the table's
motion on every one of those scans (1.0-2.0 µm rms; a still table's 0.1-0.37 µm), so the bound
now carries what that motion leaves (``trace_bound.TABLE_FLOOR``)."""

from __future__ import annotations

import numpy as np
import pytest
from kits.records_kit import still_record

import server.servo.loop as loop_module
from server.bench.trial_rig import TrialRig
from server.bench.trials import Trial, trial_sample
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation.estimator import PoseEstimator, make_reference
from server.estimation.segmentation import SegmentationParams
from server.geometry.transforms import pose_error
from server.servo.loop import ServoParams, platform_plane_hint
from server.servo.observe import acquire
from server.servo.params import JobState
from server.servo.session import build_reference
from server.servo.settle import vouches
from server.servo.trace_bound import TABLE_STILL_UM, records_bound, table_floor

_TOL = (0.005, 0.05)  # the fast strategy's
# Two scans of the tester's kind (mm x3, deg x3): they agree within the tolerance by chance,
# each with the σ its residuals gave.
_ERRORS = [
    [0.0021, -0.0012, 0.0008, 0.021, -0.018, 0.012],
    [0.0017, -0.0009, 0.0011, 0.028, -0.011, 0.019],
]
_STD = [0.0003, 0.0003, 0.0003, 0.012, 0.010, 0.008]
_TRUE_R_DEG = 0.24  # what such a series was truly off


def _bound(table_um: float | None):  # type: ignore[no-untyped-def]
    records = [
        still_record(i, e, pose_std=np.asarray(_STD), table_um=table_um)
        for i, e in enumerate(_ERRORS)
    ]
    return records_bound(records, dt_s=0.1, own_pattern="half", tol=_TOL, method="pca+icp")


def test_a_still_tables_series_keeps_its_bound_and_its_verdict() -> None:
    quiet = _bound(0.3)
    unread = _bound(None)
    assert quiet is not None and unread is not None
    assert quiet.bound_r_deg == unread.bound_r_deg  # a still table's reading adds nothing
    assert vouches(quiet, tol=_TOL)
    assert not np.any(table_floor(TABLE_STILL_UM) > 0.0)


def test_a_series_whose_plate_shows_the_table_moving_is_not_vouched_on_two_scans() -> None:
    moving = _bound(1.5)
    assert moving is not None
    assert not vouches(moving, tol=_TOL)  # more scans first: they must show it settled
    assert moving.bound_r_deg >= _TRUE_R_DEG


def test_the_pipeline_reports_the_tables_motion_its_plate_read() -> None:
    """The fly's scans at the rig's default 0.3 µm of vibration and at 3 µm: the plate's reading
    is in the report (``ArtefactReport.table_um``), beyond a still table's only in the second."""
    rig = SimulatedRig(preset="half", sample="fly", seed=0, realism="rig")
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 0.0, 0.0, 5.0])
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    params = SegmentationParams()
    reference = make_reference(rig.scanner.acquire(), params=params, platform_plane_hint=hint)
    estimator = PoseEstimator(method="pca+icp", params=params, reference=reference)
    read = {}
    for vibration_um in (0.3, 3.0):
        rig.set_artefacts({"motion": {"vibration_um": vibration_um}})
        estimate = estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
        assert estimate.artefacts is not None and estimate.artefacts.table_um is not None
        read[vibration_um] = estimate.artefacts.table_um
    assert read[0.3] < TABLE_STILL_UM < read[3.0], read


@pytest.mark.slow
def test_the_testers_vibrating_fly_is_not_called_converged_beyond_3x(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The tester's case made deterministic: the rig's clock charged a fixed 1.5 s of compute
    an iteration (a loaded machine's; the real charge varies with the load, which moves the
    vibration's phase at each scan), the table at 4 µm rms and 60 µm/min of creep. Before the
    plate's reading was weighed, seed 8 converged on 2 scans (bound ±0.111°) truly 0.329°
    off; now it takes more scans, which do not settle."""
    monkeypatch.setattr(loop_module, "compute_s", lambda timings: 1.5)
    trial = Trial(
        test=1,
        lambda_t=3,
        lambda_r=0.52,
        sample="fly",
        reference_pose=[4.0, 4.5, 1.0, 0.0, 0.0, 5.0],
        initial_pose=[4.4, 4.2, 1.1, 2.0, -1.0, 12.0],
        artefacts={"motion": {"creep_um_per_min": 60.0, "vibration_um": 4.0}},
    )
    servo = ServoParams(
        method="pca+icp",
        lambda_t=trial.lambda_t,
        lambda_r=trial.lambda_r,
        tol_t_mm=trial.tol_t_mm,
        tol_r_deg=trial.tol_r_deg,
        acquire_followup=False,
        strategy="fast",
    )
    rig = SimulatedRig(
        preset="half",
        sample=trial_sample("fly", None),
        seed=1008,
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
    )
    rig.place_sample_at_pose(trial.reference())
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    T_ref_true = rig.true_T_oct_sample()
    reference = build_reference(
        scan.volume, method="pca+icp", params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    rig.new_session()
    rig.set_artefacts({})
    rig.place_sample_at_pose(trial.initial_pose)
    assert trial.artefacts is not None
    rig.set_artefacts(trial.artefacts)
    setup = TrialRig(rig=rig, reference=reference, T_ref_true=T_ref_true, reference_session=None)
    result = setup.loop(servo).run()
    true_r_deg = float(np.linalg.norm(pose_error(T_ref_true, rig.true_T_oct_sample())[3:]))
    tol_r_deg = servo.tolerances()[1]
    assert result.state != JobState.CONVERGED or true_r_deg <= 3.0 * tol_r_deg, (
        result.reason,
        true_r_deg,
    )
    # What limits it named (the plate read the table moving on its last scan), not only
    # "too noisy for this tolerance" (the eleventh session's outside case).
    assert result.state == JobState.CONVERGED or "table moving along the beam" in result.reason
