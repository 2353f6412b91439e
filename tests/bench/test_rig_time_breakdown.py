"""Where the rig time goes (issue 27): each advance of the rig clock is booked to its cause by
the device or the loop that spends it (``clock.RigTimeLedger``), a demo trial's
``rig_time_breakdown_s`` sums to its ``rig_time_s``, and the report prints the set's medians."""

from __future__ import annotations

import itertools
import math
import sys

import numpy as np
import pytest
from kits.put_back import fly_put_back

from server.bench.demo import load_trials, run_demo
from server.bench.operator import Operator
from server.devices.clock import RIG_TIME_CAUSES, SimulatedClock
from server.devices.presets import grid_window, lateral_pattern
from server.devices.sim.hexapod import SF3000_BS, SimulatedHexapod
from server.devices.sim.oct import TELESTO_II
from server.devices.sim.rig import CalibrationError, SimulatedRig

SETTLE_S = SF3000_BS.settle_s


class RecordingClock(SimulatedClock):
    """A fake rig clock: a simulated one that also notes, per advance, its cause, its pattern
    and the module that called it (the source the time is booked at)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[str, str | None, str, float]] = []

    def advance(self, seconds: float, *, cause="idle", pattern=None) -> None:  # type: ignore[override]
        caller = sys._getframe(1).f_globals["__name__"]
        self.calls.append((cause, pattern, caller, seconds))
        super().advance(seconds, cause=cause, pattern=pattern)


def test_a_simulated_clock_books_each_advance_to_its_cause() -> None:
    clock = SimulatedClock(start_s=3.0)
    before = clock.ledger()
    clock.advance(0.5, cause="acquisition", pattern="coarse")
    clock.advance(0.25, cause="acquisition", pattern="window")
    clock.advance(0.25, cause="acquisition", pattern="window")
    clock.advance(0.1, cause="move")
    clock.advance(0.15, cause="settle")
    clock.advance(0.02, cause="compute")
    clock.advance(30.0)  # nothing said: time that passes with the rig doing nothing
    spent = clock.ledger().since(before)
    assert spent.seconds == {
        "acquisition": 1.0,
        "move": 0.1,
        "settle": 0.15,
        "compute": 0.02,
        "idle": 30.0,
    }
    assert spent.acquisitions == {"coarse": (1, 0.5), "window": (2, 0.5)}
    assert spent.total_s == pytest.approx(clock.now_s() - 3.0, abs=1e-12)
    with pytest.raises(ValueError, match="cause"):
        clock.advance(1.0, cause="coffee")  # type: ignore[arg-type]
    assert clock.now_s() == pytest.approx(3.0 + 31.27)  # the refused advance: none


def test_the_devices_book_their_time_where_they_spend_it() -> None:
    """The scanner books each acquisition with its pattern's kind, the hexapod its travel and
    its settling apart; a halted or refused move books no settling."""
    clock = RecordingClock()
    rig = SimulatedRig(preset="quarter", sample="fly", seed=3)
    rig.clock = rig.scanner.clock = rig.hexapod.clock = clock
    preset = rig.preset
    window = grid_window(preset, lo_mm=(2.0, 2.5), hi_mm=(5.0, 6.0))
    for pattern in (preset, lateral_pattern(preset, 2), window):
        rig.scanner.acquire_pattern(pattern)
    rig.hexapod.move_relative(translation_mm=[1.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    expected_acq = [TELESTO_II.acquisition_s(p.shape) for p in (preset, lateral_pattern(preset, 2))]
    expected_acq.append(TELESTO_II.acquisition_s(window.shape))
    assert clock.calls == [
        ("acquisition", "full", "server.devices.sim.oct", pytest.approx(expected_acq[0])),
        ("acquisition", "coarse", "server.devices.sim.oct", pytest.approx(expected_acq[1])),
        ("acquisition", "window", "server.devices.sim.oct", pytest.approx(expected_acq[2])),
        ("move", None, "server.devices.sim.hexapod", pytest.approx(0.1)),  # 1 mm at 10 mm/s
        ("settle", None, "server.devices.sim.hexapod", SETTLE_S),
    ]
    ledger = clock.ledger()
    assert ledger.acquisitions["window"] == (1, pytest.approx(expected_acq[2]))
    assert ledger.total_s == pytest.approx(clock.now_s())
    # A refused move costs nothing; a halt books no settling.
    hexapod = SimulatedHexapod(clock=RecordingClock())
    hexapod.stop()
    hexapod.clear_fault()
    assert hexapod.clock.ledger().total_s == 0.0


def test_the_loop_books_its_compute_and_each_part_adds_up_to_the_rig_time() -> None:
    """Quarter preset, real pipeline, a fake clock that records each advance's caller: the
    acquisitions are the scanner's (one per record plus the follow-up, each its grid's time),
    the travel and the settling the hexapod's (one settling per move), the compute the
    loop's (each record's estimate and control); the parts sum to the run's rig time."""
    clock = RecordingClock()
    put_back = fly_put_back(preset="quarter", clock=clock)
    rig, loop = put_back.rig, put_back.loop()
    assert loop.clock is clock
    clock.calls.clear()
    before = clock.ledger()
    result = loop.run()
    assert result.state == "converged", result.reason
    spent = clock.ledger().since(before)
    assert spent.total_s == pytest.approx(result.rig_time_s, abs=1e-9)
    sources = {cause: {c[2] for c in clock.calls if c[0] == cause} for cause in RIG_TIME_CAUSES}
    assert sources == {
        "acquisition": {"server.devices.sim.oct"},
        "move": {"server.devices.sim.hexapod"},
        "settle": {"server.devices.sim.hexapod"},
        "compute": {"server.servo.loop"},
        "idle": set(),
    }
    records = result.records
    acq = rig.scanner.acquisition_s
    assert spent.acquisitions == {
        "full": (len(records) + 1, pytest.approx(acq * (len(records) + 1)))
    }
    qs = [r.robot_q for r in records] + [rig.hexapod.q()]
    moved = [b for a, b in itertools.pairwise(qs) if np.any(a != b)]
    assert spent.seconds["settle"] == pytest.approx(len(moved) * SETTLE_S)
    travel = sum(SF3000_BS.travel_s(b - a) for a, b in itertools.pairwise(qs))
    assert spent.seconds["move"] == pytest.approx(travel)
    computes = sum(r.timings_s["estimate.total"] + r.timings_s["control"] for r in records)
    computes += result.followup_estimate.timings_s["total"]
    assert spent.seconds["compute"] == pytest.approx(computes)
    assert spent.seconds["idle"] == 0.0


def test_a_demo_trial_has_its_breakdown_and_the_report_its_median() -> None:
    """The JSON's ``rig_time_breakdown_s`` sums to the trial's ``rig_time_s`` (an operator's
    hands are idle time), its ``acquisitions`` per kind; the text report prints the medians."""
    trial = {t.test: t for t in load_trials()}[6]
    doc = run_demo(
        trials=[trial],
        methods=["pca+icp"],
        preset="quarter",
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        strategy="fast",
    )
    (row,) = doc["trials"]
    parts = row["rig_time_breakdown_s"]
    assert set(parts) == set(RIG_TIME_CAUSES)
    assert math.fsum(parts.values()) == pytest.approx(row["rig_time_s"], abs=1e-9)
    assert parts["acquisition"] > 0 and parts["move"] > 0 and parts["compute"] > 0
    assert parts["idle"] == row["hand_replacements"] * Operator().seconds
    acquisitions = row["acquisitions"]
    assert sum(a["count"] for a in acquisitions.values()) == row["iterations"]
    assert math.fsum(a["seconds"] for a in acquisitions.values()) == pytest.approx(
        parts["acquisition"]
    )
    kinds = {"full": 0, "window": 0, "coarse": 0}  # the records' own pattern names
    for name, n in row["patterns"].items():
        kinds["window" if "@" in name else "coarse" if "/" in name else "full"] += n
    assert {k: a["count"] for k, a in acquisitions.items()} == {k: n for k, n in kinds.items() if n}
    summary = doc["summary"]
    assert summary["median_rig_time_breakdown_s"] == parts
    table = doc["methods"]["pca+icp"]["table"]
    assert "rig time per trial, median of each part:" in table
    assert (
        f"settle {parts['settle']:.2f} s" in table and f"compute {parts['compute']:.2f} s" in table
    )
