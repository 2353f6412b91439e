"""The rig clock: what an acquisition and a move cost on a real rig, the loop's ``rig_time_s``
beside its compute time, and where it is reported (demo JSON, job events, trace, metrics)."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from kits.api_testkit import (
    NEAR_POSE,
    follow_events,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)
from kits.put_back import fly_put_back

from server.bench.demo import load_trials, run_demo, run_trial
from server.devices.clock import SimulatedClock, WallClock, rig_clock_of
from server.devices.interfaces import HexapodLimitError, RigClock
from server.devices.presets import PRESETS
from server.devices.sim.hexapod import SF3000_BS, SimulatedHexapod
from server.devices.sim.oct import TELESTO_II, SimulatedOct
from server.devices.sim.rig import CalibrationError, SimulatedRig

LINE_S = 1.0 / 76_000.0  # one A-scan period of the Telesto-II
SETTLE_S = SF3000_BS.settle_s


class EmptyScene:
    def bodies_in_oct(self) -> list:
        return []


# --- the clocks -------------------------------------------------------------------------------


def test_simulated_clock_moves_only_when_advanced() -> None:
    clock = SimulatedClock(start_s=5.0)
    assert isinstance(clock, RigClock)
    assert clock.now_s() == 5.0
    clock.advance(0.25)
    clock.advance(0.0)
    assert clock.now_s() == 5.25
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="non-negative"):
            clock.advance(bad)
    assert clock.now_s() == 5.25


def test_wall_clock_ignores_advance_and_devices_lend_theirs() -> None:
    wall = WallClock()
    assert isinstance(wall, RigClock)
    t = wall.now_s()
    wall.advance(100.0)  # the time has passed already on a real rig
    assert wall.now_s() - t < 50.0
    hexapod = SimulatedHexapod()
    assert rig_clock_of([object(), hexapod]) is hexapod.clock
    assert isinstance(rig_clock_of([object()]), WallClock)


def test_a_simulated_rig_shares_one_clock() -> None:
    rig = SimulatedRig(preset="quarter")
    assert rig.scanner.clock is rig.clock and rig.hexapod.clock is rig.clock


# --- acquisitions -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["full", "half", "quarter"])
def test_an_acquisition_costs_its_ascans_over_the_line_rate_plus_flyback(name: str) -> None:
    nx, ny, _ = PRESETS[name].shape
    expected = nx * ny / 76_000.0 + ny * TELESTO_II.flyback_s
    assert TELESTO_II.acquisition_s(PRESETS[name].shape) == pytest.approx(expected, rel=1e-12)
    assert TELESTO_II.flyback_s == pytest.approx(LINE_S)
    if name == "full":  # the paper's 400 x 450 volume: 2.37 s
        assert round(expected, 2) == 2.37
        return
    scanner = SimulatedOct(EmptyScene(), preset=PRESETS[name])
    volume = scanner.acquire()
    assert scanner.clock.now_s() == pytest.approx(expected, rel=1e-12)
    assert volume.metadata["acquisition_s"] == pytest.approx(expected, rel=1e-12)
    scanner.acquire_linear([[0, 0]])  # a linear acquisition scans the whole raster too
    assert scanner.clock.now_s() == pytest.approx(2 * expected, rel=1e-12)


def test_presets_take_their_own_time() -> None:
    seconds = {n: TELESTO_II.acquisition_s(p.shape) for n, p in PRESETS.items()}
    assert seconds["half"] == pytest.approx(225 * 201 * LINE_S)  # 0.595 s
    assert seconds["quarter"] == pytest.approx(113 * 101 * LINE_S)  # 0.150 s
    assert seconds["quarter"] < seconds["half"] < seconds["full"]


# --- moves -------------------------------------------------------------------------------


def test_a_move_costs_its_travel_at_top_speed_plus_settling() -> None:
    hexapod = SimulatedHexapod()
    hexapod.move_relative(translation_mm=[1.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    assert hexapod.clock.now_s() == pytest.approx(0.1 + SETTLE_S)  # 1 mm at 10 mm/s
    assert 0.1 <= SETTLE_S <= 0.2
    # Rotation-dominated: 0.1 mm (0.01 s) and 3° about z (0.3 s at 10°/s): the angular time.
    t = hexapod.clock.now_s()
    hexapod.move_relative(translation_mm=[0.1, 0.0, 0.0], rotation_deg=[0.0, 0.0, 3.0])
    assert hexapod.clock.now_s() - t == pytest.approx(0.3 + SETTLE_S)
    assert SF3000_BS.move_s([0.1, 0, 0, 0, 0, 3.0]) == pytest.approx(0.3 + SETTLE_S)
    # Below the resolution nothing moves and nothing settles; a refused move costs nothing.
    t = hexapod.clock.now_s()
    hexapod.move_relative(translation_mm=[0.00005, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    with pytest.raises(HexapodLimitError):
        hexapod.move_absolute([30.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert hexapod.clock.now_s() == t
    assert SF3000_BS.move_s(np.zeros(6)) == 0.0


def test_a_realtime_move_costs_the_same_rig_time() -> None:
    fast, slow = SimulatedHexapod(), SimulatedHexapod(realtime=True, slice_s=0.001)
    for hexapod in (fast, slow):
        hexapod.move_absolute([0.02, 0.0, 0.0, 0.0, 0.0, 0.01])  # 2 ms of travel (asleep)
    np.testing.assert_array_equal(slow.q(), fast.q())
    assert slow.clock.now_s() == pytest.approx(fast.clock.now_s())
    assert fast.clock.now_s() == pytest.approx(0.002 + SETTLE_S)


def test_a_realtime_rig_scans_in_its_rig_time_and_gives_the_same_volume() -> None:
    """``realtime``: an acquisition (full pattern, coarse pattern, window) returns no sooner
    than a real scanner's would, with the same bytes and the same rig clock as without."""
    from server.devices.presets import grid_window, lateral_pattern

    paced, fast = (
        SimulatedRig(preset="quarter", sample="fly", seed=3, realtime=flag)
        for flag in (True, False)
    )
    assert paced.scanner.realtime and paced.hexapod.realtime and not fast.scanner.realtime
    preset = paced.preset
    window = grid_window(preset, lo_mm=(2.0, 2.5), hi_mm=(5.0, 6.0))
    for pattern in (preset, lateral_pattern(preset, 2), window):
        before = time.monotonic()
        volume = paced.scanner.acquire_pattern(pattern)
        took_s = time.monotonic() - before
        expected_s = TELESTO_II.acquisition_s(pattern.shape)
        assert took_s >= expected_s - 0.002, (pattern.name, took_s, expected_s)
        np.testing.assert_array_equal(volume.data, fast.scanner.acquire_pattern(pattern).data)
    assert paced.clock.now_s() == pytest.approx(fast.clock.now_s())


def test_serve_realtime_reaches_the_simulated_rig(tmp_path) -> None:
    """``serve --realtime`` (or ``[scanner.sim] realtime = true``) paces the simulated rig;
    with ``--rig`` the flag is refused: the file says it."""
    from server.cli import _serve_settings, build_parser
    from server.rigs.connect import _simulated_rig

    parser = build_parser()
    settings, why_not = _serve_settings(
        parser.parse_args(["serve", "--data-dir", str(tmp_path), "--realtime"])
    )
    assert why_not is None and settings is not None and settings.realtime
    sim = _simulated_rig(settings.rig_config())
    assert sim.scanner.realtime and sim.hexapod.realtime
    default, _ = _serve_settings(parser.parse_args(["serve", "--data-dir", str(tmp_path)]))
    assert default is not None and not _simulated_rig(default.rig_config()).scanner.realtime
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text('[rig]\nid = "bench-1"\n[scanner]\ndriver = "sim"\n')
    refused, why = _serve_settings(
        parser.parse_args(
            ["serve", "--data-dir", str(tmp_path), "--rig", str(rig_file), "--realtime"]
        )
    )
    assert refused is None and why is not None and "--realtime" in why and "[scanner.sim]" in why


# --- the loop ----------------------------------------------------------------------------


def test_loop_records_carry_rig_time_that_adds_up_the_costs() -> None:
    """Quarter preset, real pipeline: each iteration's rig time is its acquisition, its
    compute (estimate and control) and its move with settling; the run adds the follow-up."""
    put_back = fly_put_back(preset="quarter")
    rig = put_back.rig
    loop = put_back.loop()
    assert loop.clock is rig.clock
    start = rig.clock.now_s()
    result = loop.run()
    records = result.records
    assert result.state == "converged", result.reason  # ~30 iterations, under 1 s here
    assert result.followup_estimate is not None
    acq = rig.scanner.acquisition_s
    qs = [r.robot_q for r in records] + [rig.hexapod.q()]
    previous = 0.0
    for k, r in enumerate(records):
        compute = r.timings_s["estimate.total"] + r.timings_s["control"]
        move = SF3000_BS.move_s(qs[k + 1] - qs[k])
        assert r.rig_time_s - previous == pytest.approx(acq + compute + move, abs=1e-9)
        assert r.rig_time_s > previous
        previous = r.rig_time_s
    moves = sum(SF3000_BS.move_s(b - a) for a, b in itertools.pairwise(qs))
    computes = sum(r.timings_s["estimate.total"] + r.timings_s["control"] for r in records)
    assert records[-1].rig_time_s == pytest.approx(len(records) * acq + moves + computes)
    assert moves > len([m for m in records if m.step_scale > 0]) * SETTLE_S
    tail = result.rig_time_s - records[-1].rig_time_s  # the follow-up acquisition counts too
    assert tail == pytest.approx(acq + result.followup_estimate.timings_s["total"])
    assert result.rig_time_s == pytest.approx(rig.clock.now_s() - start)


# --- where it is reported ---------------------------------------------------------------------


def test_demo_json_has_rig_time_per_trial_and_its_median() -> None:
    trial = {t.test: t for t in load_trials()}[6]
    doc = run_demo(
        trials=[trial],
        methods=["pca+icp"],
        preset="quarter",
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
    )
    (row,) = doc["trials"]
    acq = TELESTO_II.acquisition_s(PRESETS["quarter"].shape)
    assert row["rig_time_s"] > row["iterations"] * acq
    assert doc["summary"]["median_rig_time_s"] == row["rig_time_s"]
    assert f"{row['rig_time_s']:6.1f}s" in doc["methods"]["pca+icp"]["table"]
    assert "rig time per trial: median" in doc["methods"]["pca+icp"]["table"]
    short = run_trial(trial, preset="quarter", max_iterations=2)
    assert short.to_json()["rig_time_s"] == pytest.approx(short.rig_time_s)
    assert 2 * acq < short.rig_time_s < row["rig_time_s"]


def test_job_events_trace_and_metrics_carry_rig_time(tmp_path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json={})
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        events = [e["data"] for e in follow_events(api, jid) if e["event"] == "iteration"]
        rig = [e["rig_time_s"] for e in events]
        acq = TELESTO_II.acquisition_s(PRESETS["quarter"].shape)
        assert len(rig) >= 3 and rig[0] >= acq
        # Each iteration costs at least its scan: the coarsest the fast plan takes has 4x fewer
        # A-scans per axis (16x less time), a window of the grid lies between that and acq.
        assert all(b - a >= acq / 16 for a, b in itertools.pairwise(rig))
        assert rig[-1] > events[-1]["time_s"]  # rig seconds, not compute seconds

        rows = api.get(f"/api/v1/jobs/{jid}/trace", role="viewer").json()["rows"]
        assert [row["rig_time_s"] for row in rows] == rig
        csv = api.get(f"/api/v1/jobs/{jid}/trace?format=csv", role="viewer").text
        lines = csv.strip().splitlines()
        col = lines[0].split(",").index("rig_time_s")
        assert [float(line.split(",")[col]) for line in lines[1:]] == pytest.approx(rig)

        text = api.get("/metrics", role="viewer").text
        assert f'octservo_servo_iteration_rig_seconds_count{{rig="sim"}} {float(len(rig))}' in text
        total = next(
            float(line.split()[-1])
            for line in text.splitlines()
            if line.startswith("octservo_servo_iteration_rig_seconds_sum")
        )
        assert total == pytest.approx(rig[-1])
