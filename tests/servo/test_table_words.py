"""A moving table named where it is what limits a job (the eleventh session's outside case):
a fly under 5-8 µm rms of 10 Hz table vibration failed with "the pose estimate is too noisy
for this tolerance or the robot does not follow the commands" and, at 8 µm, "the sample
changed since its reference"; under 2-3 µm one settled "the estimate's floor with pca+icp on
this sample". The plate read the table's motion on every scan (``ArtefactReport.table_um``);
the words now say it, with its remedy."""

from __future__ import annotations

import numpy as np
from kits.records_kit import still_record

from server.estimation.artefacts import TABLE_MOVING_UM, ArtefactReport, ScanMotion
from server.servo.settle import settled_words
from server.servo.trace_bound import records_bound

_TOL = (0.005, 0.05)


def test_a_scan_whose_plate_read_the_table_moving_says_so_with_its_remedy() -> None:
    words = ArtefactReport(table_um=3.0).words()
    assert words is not None
    assert "table moving along the beam" in words and "3.0 µm rms" in words
    assert "Remedy: check the table's isolation from vibration" in words
    assert ArtefactReport(table_um=3.0).found


def test_a_still_tables_reading_says_nothing() -> None:
    report = ArtefactReport(table_um=0.4)
    assert report.words() is None and not report.found
    assert ArtefactReport(table_um=None).words() is None


def test_the_remedy_is_said_once_where_the_surface_saw_the_motion_too() -> None:
    words = ArtefactReport(table_um=3.0, motion=ScanMotion(1.2, 3.0, True, False)).words()
    assert words is not None
    assert words.count("isolation from vibration") == 1
    assert "table moving along the beam" in words


def _bound(table_um: float | None):  # type: ignore[no-untyped-def]
    errors = [[0.002, -0.001, 0.001, 0.05 * s, -0.04 * s, 0.03 * s] for s in (1, -1, 1, -1, 1)]
    std = [0.001, 0.001, 0.001, 0.06, 0.06, 0.06]
    records = [
        still_record(i, e, pose_std=np.asarray(std), table_um=table_um)
        for i, e in enumerate(errors)
    ]
    return records_bound(records, dt_s=0.1, own_pattern="half", tol=_TOL, method="pca+icp")


def test_a_settled_end_on_a_moving_table_blames_the_table_not_the_sample() -> None:
    moving, still = _bound(3.0), _bound(0.3)
    assert moving is not None and still is not None
    assert moving.table_um == 3.0 and still.table_um == 0.3
    words = settled_words(moving, tol=_TOL, method="pca+icp")
    assert words is not None, moving
    assert "what the table's motion leaves" in words and "3.0 µm rms" in words
    assert "isolation from vibration" in words
    assert "floor with pca+icp on this sample" not in words
    calm = settled_words(still, tol=_TOL, method="pca+icp")
    assert calm is not None and "floor with pca+icp on this sample" in calm
    assert TABLE_MOVING_UM > 0.3


def test_a_surface_offset_within_what_a_moving_table_blurs_is_not_called_a_change() -> None:
    """A fly under 8 µm rms of table vibration read its surface 5-8 µm above or beneath the
    reference's, ±1 µm by its fit's residuals, and its stall was told "the sample changed
    since its reference" and may not be this reference's. The table's motion beyond a still
    table's now counts in the offset's standard error; on a still table it reads changed."""
    from server.estimation.estimate_quality import change_figures
    from server.estimation.icp import IcpResult

    res = IcpResult(
        T_ref_cur=np.eye(4),
        fitness=0.9,
        inlier_rmse_mm=0.002,
        init="previous",
        surface_offset_um=7.0,
        surface_offset_std_um=1.0,
        matched_reference_fraction=0.97,
    )
    assert change_figures(res, table_um=0.3)["changed"]
    assert change_figures(res, table_um=None)["changed"]
    shaken = change_figures(res, table_um=8.0)
    assert not shaken["changed"]
    assert shaken["surface_offset_std_um"] is not None and shaken["surface_offset_std_um"] > 7.0
