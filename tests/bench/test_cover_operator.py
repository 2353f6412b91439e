"""A cover whose reflection blanks the sample (issue 21): its remedy names the cover and the
tilt a hand gives it, no other blank gets one, and the demo's simulated operator follows it
(tilts the simulator's cover, 30 s of rig time) so that the trial goes on to its end."""

from __future__ import annotations

import types
from typing import Any

import numpy as np
import pytest

from server.bench.demo import load_trials, run_trial
from server.bench.operator import Operator
from server.devices.sim.artefact_covers import cover_faces, default_T_oct_platform
from server.devices.sim.artefacts import parse_artefacts
from server.devices.sim.rig import SimulatedRig
from server.estimation.artefacts import ArtefactReport, Interface
from server.geometry.transforms import rotation_from_theta_u
from server.servo.cover_tilt import CoverTilt, cover_tilt

#: A face that clips the camera in every A-scan, nothing found beneath it.
_BLANKING = {"depth_mm": 1.4, "tilt_deg": 0.2, "share": 1.0, "saturated": 1.0, "blanked": 1.0}


def _estimate(*interfaces: Interface) -> Any:
    """What ``cover_tilt`` reads of an estimate: its artefact report."""
    return types.SimpleNamespace(artefacts=ArtefactReport(interfaces=interfaces))


def test_a_blanking_coverslip_or_liquid_gets_a_tilt_and_nothing_else_does() -> None:
    tilt = cover_tilt(_estimate(Interface(kind="liquid", **_BLANKING)))
    assert isinstance(tilt, CoverTilt) and tilt.cover == "liquid"
    assert 2.0 <= tilt.tilt_deg <= 3.0
    out = tilt.to_json()
    assert out["kind"] == "tilt_cover" and out["words"] == tilt.words()
    assert "tilt the liquid's surface by 2-3°" in out["words"] and "1.40 mm deep" in out["why"]
    # A dish's floor lies beneath the sample; a face that does not clip; no report at all.
    assert cover_tilt(_estimate(Interface(kind="dish", **_BLANKING))) is None
    clear = dict(_BLANKING, saturated=0.0, blanked=0.0)
    assert cover_tilt(_estimate(Interface(kind="coverslip", **clear))) is None
    assert cover_tilt(types.SimpleNamespace(artefacts=None)) is None  # type: ignore[arg-type]


def test_the_operator_tilts_the_cover_as_asked_with_a_hands_error() -> None:
    rig = SimulatedRig(
        realism="rig", artefacts={"cover": {"kind": "coverslip", "z_mm": 2.2}, "mirror": True}
    )
    remedy = cover_tilt(_estimate(Interface(kind="coverslip", **_BLANKING)))
    assert remedy is not None
    t0_s = rig.clock.now_s()
    done = Operator().tilt_cover(rig, remedy, rng=np.random.default_rng(3))
    assert done is not None and done["cover"] == "coverslip" and done["from_tilt_deg"] == 0.0
    cover = rig.artefacts.cover
    assert cover is not None and cover.tilt_deg == done["to_tilt_deg"]
    assert 2.0 <= abs(cover.tilt_deg) <= 3.0  # 2.5° ± 0.5°, either way
    assert cover.top_mm == 2.2 and rig.artefacts.mirror  # the rest as it was
    assert rig.clock.now_s() - t0_s == pytest.approx(Operator().seconds)
    bare = SimulatedRig(realism="rig")
    assert Operator().tilt_cover(bare, remedy, rng=np.random.default_rng(3)) is None


def test_the_operator_tilts_a_level_liquid_and_the_trial_ends_within_tolerance() -> None:
    """The artefacts set's test 8 (the ant under 1.6 mm of level liquid) at the half grid:
    the first run ends at its first scan, blanked, with a tilt_cover remedy; the operator
    tilts the liquid's surface (the rig under it) by 2-3°; the next run converges within
    5 µm / 0.05° of the truth. The artefacts recorded stay as the trial gave them."""
    trial = {t.test: t for t in load_trials(builtin="artefacts")}[8]
    r = run_trial(trial, method="pca+icp", preset="half", realism="rig", strategy="fast")
    assert r.cover_tilts is not None and len(r.cover_tilts) == 1, r.reason
    (tilt,) = r.cover_tilts
    assert tilt["cover"] == tilt["seen"] == "liquid" and tilt["then"] == "converged"
    assert 2.0 <= abs(tilt["to_tilt_deg"]) <= 3.0
    assert r.artefacts == {"cover": {"kind": "liquid", "z_mm": 1.6}}  # as given
    assert r.state == "converged" and not r.false_converged, r.reason
    e = np.asarray(r.final_true_error)
    assert 1000 * np.linalg.norm(e[:3]) <= 5.0 and np.linalg.norm(e[3:]) <= 0.05, e
    assert np.all(np.isfinite(r.initial_error))  # from the run that saw the sample
    assert r.rig_time_s > Operator().seconds and r.hand_replacements == 0


def test_the_operator_tilts_a_lost_coverslip_further_against_the_platform() -> None:
    """A coverslip lost as the robot turned the sample: its remedy asks a further tilt about
    the platform's y (``tilt_for_reference``); the operator adds it to the coverslip's tilt on
    the platform, ±0.5° by hand, beyond the 10° a blind tilt would ever need."""
    rig = SimulatedRig(
        realism="rig", artefacts={"cover": {"kind": "coverslip", "z_mm": 2.2, "tilt_deg": -2.0}}
    )
    remedy = CoverTilt(
        cover="coverslip",
        tilt_deg=2.5,
        seen_tilt_deg=2.9,
        depth_mm=0.8,
        saturated=0.0,
        blanked=0.0,
        further_tilt_deg=-10.75,
        reference_beam_deg=2.6,
    )
    done = Operator().tilt_cover(rig, remedy, rng=np.random.default_rng(3))
    assert done is not None and done["asked_further_tilt_deg"] == -10.75
    cover = rig.artefacts.cover
    assert cover is not None and abs(cover.tilt_deg - (-12.75)) <= 0.5
    assert "a further -10.8° against the platform" in remedy.words()
    assert remedy.to_json()["further_tilt_deg"] == -10.75 and "no longer shows" in remedy.why


@pytest.mark.slow
def test_a_level_coverslip_on_the_turned_ant_is_tilted_to_show_at_the_reference() -> None:
    """The artefacts set's test 5 (the ant under a level coverslip, turned 14° from its
    reference) at the half grid: blanked, the coverslip is tilted 2-3°; where it is then lost
    as the robot turns the ant, its remedy asks the further tilt against the platform that
    leaves it 1.3-3.5° off the beam at the reference pose (the simulator's geometry says
    so); the run ends honestly: converged (within 3x the tolerance of the truth), settled
    within its bound, or failed. Since the glass lies over the ant, clear of it (0.15 mm
    over it as put back, the ant 0.8 mm deeper than the paper's so that the glass lies
    within the range; at first it was given through the ant), the runs at half go either
    way after the first tilt (lost and tilted further, or on to the goal: at half the ant
    keeps ~50 points, the floor, and some runs end there, "too few points"), so the further
    tilt is checked where it is asked (``tilt_for_reference`` has its own tests)."""
    trial = {t.test: t for t in load_trials(builtin="artefacts")}[5]
    r = run_trial(trial, method="pca+icp", preset="half", realism="rig", strategy="fast")
    assert r.cover_tilts is not None and 1 <= len(r.cover_tilts) <= 2, r.reason
    first = r.cover_tilts[0]
    assert first["asked_further_tilt_deg"] is None and first["asked_tilt_deg"] == 2.5
    assert r.state in ("converged", "settled", "failed") and not r.false_converged, r.reason
    if r.state == "settled":
        assert r.bound_holds, r.reason
    if r.state == "converged":
        e = np.asarray(r.final_true_error)
        assert 1000 * np.linalg.norm(e[:3]) <= 3 * 5.0 and np.linalg.norm(e[3:]) <= 3 * 0.05, e
    if len(r.cover_tilts) == 1:
        return
    second = r.cover_tilts[1]
    assert first["then"] == "failed"
    assert second["asked_further_tilt_deg"] is not None and abs(second["to_tilt_deg"]) > 5.0
    # where the robot takes the platform: turned by the reference against the put-back
    R_go = rotation_from_theta_u(np.radians(trial.reference_pose[3:])) @ (
        rotation_from_theta_u(np.radians(trial.initial_pose[3:])).T
    )
    T_end = default_T_oct_platform()
    T_end[:3, :3] = R_go @ T_end[:3, :3]
    assert trial.artefacts is not None and trial.artefacts.cover is not None
    z_mm = trial.artefacts.cover.top_mm  # over the ant's top, clear of it (not through it)
    cover = parse_artefacts(
        {"cover": {"kind": "coverslip", "z_mm": z_mm, "tilt_deg": second["to_tilt_deg"]}}
    ).cover
    assert cover is not None
    faces = cover_faces(cover, T_oct_platform=T_end, x_mm=np.zeros(1), y_mm=np.zeros(1))
    assert 1.3 < float(faces.tilt_deg[0, 0]) < 3.5
