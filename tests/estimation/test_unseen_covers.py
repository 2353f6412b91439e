"""Covers the volume does not give away (issue 21), on the simulator's own volumes at ``rig``
realism, with the demo's calibration error (``trial_rig``):

- a coverslip tilted 5° over the ant shows no face (its reflection misses the fibre), yet
  delays the sample by (n − 1)·t = 78 µm: the platform beneath it reads as much deeper than
  at the reference against the robot's prediction, and the judge does not use the scan;
- a glass dish tilted 16° by the hexapod (the artefacts set's branch at its end pose) shows
  its top face in part of the field only: found as a glass floor, the sample segmented above
  it (before: the glass top's returns passed for the sample, 40 % of the cloud matched)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from server.bench.demo import trial_rig
from server.bench.trials import Trial, load_trials
from server.estimation.estimator import PoseEstimate
from server.estimation.platform_shift import UNSEEN_LAYER_UM
from server.servo.judge import cover_problem
from server.servo.observe import acquire

#: Where the hexapod ended the artefacts set's test 6 (the branch on a dish) at the full grid.
DISH_END_Q = [0.908, 0.741, 0.134, -8.518, 13.448, -6.27]


def _trial(test: int, artefacts: dict | None) -> Trial:
    trial = next(t for t in load_trials(builtin="artefacts") if t.test == test)
    data = trial.model_dump(exclude={"artefacts"}, exclude_none=True)
    return Trial.model_validate(data if artefacts is None else {**data, "artefacts": artefacts})


def _at_reference(artefacts: dict | None) -> PoseEstimate:
    """The ant (test 5's) put back exactly at its reference pose in a new session."""
    setup = trial_rig(_trial(5, artefacts), preset="half", realism="rig")
    rig = setup.rig
    rig.place_sample(T_oct_sample=setup.T_ref_true)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    return setup.reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)


def _judged(estimate: PoseEstimate) -> str | None:
    run = SimpleNamespace(cover=None, floor=None, layer_um=None)
    return cover_problem(run, estimate, on_reference_grid=True)  # type: ignore[arg-type]


@pytest.mark.slow
def test_an_unseen_coverslip_is_told_by_the_platform_beneath_it() -> None:
    clean = _at_reference(None)
    assert clean.quality.platform_offset_um is not None
    shift = clean.quality.platform_shift_um
    assert shift is not None and abs(shift) < UNSEEN_LAYER_UM / 2, shift
    assert _judged(clean) is None
    covered = _at_reference({"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 5.0}})
    report = covered.artefacts
    assert report is not None and not report.interfaces, report  # no face shows
    shift = covered.quality.platform_shift_um
    assert shift is not None and 55.0 < shift < 100.0, shift  # 78 µm of glass delay
    words = _judged(covered)
    assert words is not None and "deeper than at the reference" in words, words
    assert "coverslip" in words and "Remedy" in words


@pytest.mark.slow
def test_a_dish_the_hexapod_tilted_is_a_floor_the_sample_rests_above() -> None:
    # The full grid, as the set runs it: at the half grid's threshold its top shows nowhere.
    setup = trial_rig(_trial(6, {"cover": {"kind": "dish"}}), preset="full", realism="rig")
    rig = setup.rig
    rig.hexapod.move_absolute(DISH_END_Q)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    estimate = setup.reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
    report = estimate.artefacts
    assert report is not None and [i.kind for i in report.interfaces] == ["dish"], report
    share = estimate.quality.match_share
    assert share is not None and share > 0.9, share
    assert estimate.quality.platform_offset_um is None  # the glass's top, not the platform
    true_top = rig.true_T_oct_platform()
    normal, origin = true_top[:3, 2], true_top[:3, 3]
    # above the glass (0.17 mm over the platform) by the branch's 1.1 mm at least
    height = -(estimate.points_mm - origin) @ normal
    assert np.percentile(np.abs(height), 1) > 0.8, np.percentile(np.abs(height), [0, 1, 5])


@pytest.mark.slow
def test_a_level_coverslip_blanks_the_sample_and_says_how_to_undo_it() -> None:
    """Facing the beam, a coverslip's reflection (66 dB over the floor) clips the camera in
    every A-scan: the streak buries the ant's surface (measured at the full grid: 0.3 dB over
    the streak's median, 26 dB over the floor without the cover). No point can be had, and
    the words say why and what to do (tests 5 and 8 of the artefacts set)."""
    setup = trial_rig(_trial(5, None), preset="half", realism="rig")
    rig = setup.rig
    rig.set_artefacts({"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": 0.0}})
    rig.place_sample(T_oct_sample=setup.T_ref_true)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    estimate = setup.reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
    assert len(estimate.points_mm) < 50
    report = estimate.artefacts
    assert report is not None and len(report.interfaces) == 1, report
    face = report.interfaces[0]
    assert face.kind == "coverslip" and face.blanks, face
    words = report.words()
    assert words is not None and "saturates the camera" in words, words
    assert "tilt the coverslip by 2-3°" in words and "lift it" in words


@pytest.mark.slow
def test_a_dish_too_faint_for_the_threshold_shows_in_the_mean_a_scan() -> None:
    """At the half grid the tilted dish's top crosses no A-scan's threshold: only the plate,
    seen 88 µm deeper through the glass, which would read as an unseen cover over the sample.
    The mean A-scan above the plate shows the glass top (+7.5 dB at 0.25 mm over it in the
    soak's dish), so the platform's shift is not read and the dish is reported."""
    setup = trial_rig(_trial(6, {"cover": {"kind": "dish"}}), preset="half", realism="rig")
    rig = setup.rig
    rig.hexapod.move_absolute(DISH_END_Q)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    estimate = setup.reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
    report = estimate.artefacts
    assert report is not None and [i.kind for i in report.interfaces] == ["dish"], report
    assert report.interfaces[0].share == 0.0  # in no A-scan's first return
    assert estimate.quality.platform_shift_um is None
    words = report.words()
    assert words is not None and "mean A-scan" in words, words


@pytest.mark.slow
def test_a_coverslip_seen_then_tilted_out_of_view_has_its_delay_taken_off() -> None:
    """The same coverslip as above, first tilted 2.5° (its faces show: its thickness read
    and remembered), then 5° (no face): the estimator takes the glass's 78 µm off along the
    beam, the platform's shift agreeing, and the pose lies where the clean scan's does."""
    setup = trial_rig(_trial(5, None), preset="half", realism="rig")
    rig = setup.rig
    rig.place_sample(T_oct_sample=setup.T_ref_true)
    estimator = setup.reference.estimator

    def estimate(tilt_deg: float | None) -> PoseEstimate:
        cover = {} if tilt_deg is None else {"cover": {"kind": "coverslip", "z_mm": 2.2}}
        if tilt_deg is not None:
            cover["cover"]["tilt_deg"] = tilt_deg
        rig.set_artefacts(cover)
        scan = acquire(
            scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration
        )
        return estimator.estimate(scan.volume, platform_plane_hint=scan.hint)

    clean = estimate(None)
    seen = estimate(2.5)
    assert seen.artefacts is not None and seen.artefacts.interfaces[0].corrected
    assert seen.quality.unseen_layer_um is None
    unseen = estimate(5.0)
    assert unseen.artefacts is not None and not unseen.artefacts.interfaces
    layer = unseen.quality.unseen_layer_um
    assert layer is not None and layer == pytest.approx(78.0 / np.cos(np.radians(5.0)), abs=2.0)
    dz_um = (unseen.T_oct_sample[2, 3] - clean.T_oct_sample[2, 3]) * 1000.0
    assert abs(dz_um) < 3.0, dz_um
    assert _judged(unseen) is None
