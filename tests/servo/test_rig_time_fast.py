"""What the ``fast`` strategy no longer spends rig time on (issue 27): the settling wait
before a coarse look, which only steers (the scans a verdict is judged on are still taken
settled), and the hexapod's speed times Δt as a bound on one step (a move takes its own
travel time: only the rig's largest step bounds it)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from kits.kinematic import COARSE, FULL, KinematicRig
from kits.put_back import fly_put_back

from server.devices.clock import RigTimeLedger
from server.devices.interfaces import unsettled_mover
from server.devices.presets import RegionPattern, lateral_pattern
from server.devices.sim.hexapod import SF3000_BS
from server.devices.sim.motion import settle_mm
from server.devices.sim.rig import SimulatedRig
from server.servo.moves import MoveLimiter
from server.servo.records import IterationRecord
from server.servo.safety import SafetyEnvelope
from server.servo.strategy import FastParams, FastPlan


def test_a_fast_run_waits_for_the_settling_only_before_a_scan_it_judges() -> None:
    """Half preset (its coarse pattern half/2 at 80 µm), the paper's fly 18° off about z: each
    move before a coarse look books no settling (the look sees the ring: it only steers),
    each move before a window or the full pattern books the whole wait (ideal realism: the
    fixed 0.15 s); the run's parts still add up to its rig time."""
    put_back = fly_put_back(preset="half")
    rig = put_back.rig
    loop = put_back.loop(strategy="fast", acquire_followup=False)
    per_iteration: list[tuple[IterationRecord, RigTimeLedger]] = []
    last = [rig.clock.ledger()]

    def booked(record: IterationRecord) -> None:
        now = rig.clock.ledger()
        per_iteration.append((record, now.since(last[0])))
        last[0] = now

    loop.subscribe(booked)
    start = last[0]
    result = loop.run()
    assert result.state == "converged", result.reason
    before_coarse, before_grid = [], []
    for (record, spent), (following, _) in itertools.pairwise(per_iteration):
        if not np.any(record.move_translation_mm) and not np.any(record.move_rotation_deg):
            continue
        assert following.pattern is not None
        coarse = "/" in following.pattern  # "half/2": the coarse look; else the reference's grid
        (before_coarse if coarse else before_grid).append(spent.seconds["settle"])
    assert before_coarse and before_grid  # both kinds of move in the run
    assert before_coarse == [0.0] * len(before_coarse)
    assert before_grid == [pytest.approx(SF3000_BS.settle_s)] * len(before_grid)
    spent = rig.clock.ledger().since(start)
    assert math.fsum(spent.seconds.values()) == pytest.approx(result.rig_time_s, abs=1e-9)


def test_an_unsettled_move_books_its_travel_and_the_next_scan_sees_the_ring() -> None:
    """The simulated hexapod's ``move_relative_unsettled`` (``interfaces.UnsettledMover``):
    the same travel on the clock, no settling; a scan taken at once sees the whole ring
    (4 µm, ``sim.motion.settle_mm``), where the settled move's scan sees it within ±0.5 µm."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=0, realism="rig")
    mover = unsettled_mover(rig.hexapod)
    assert mover is not None
    before = rig.clock.ledger()
    mover.move_relative_unsettled(translation_mm=[0.5, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    spent = rig.clock.ledger().since(before)
    assert spent.seconds["move"] == pytest.approx(0.05) and spent.seconds["settle"] == 0.0
    motion = rig.scanner.motion

    def ring_um() -> float:
        ring = settle_mm(np.array(rig.clock.now_s()), motion=motion, move=rig.last_move_oct())
        return 1000.0 * float(np.linalg.norm(ring))

    assert ring_um() == pytest.approx(motion.settle_um)
    rig.hexapod.move_relative(translation_mm=[-0.5, 0.0, 0.0], rotation_deg=[0.0, 0.0, 0.0])
    assert rig.clock.ledger().since(before).seconds["settle"] > 0.1
    assert ring_um() <= SF3000_BS.repeatability_mm * 1000.0 + 1e-9


@pytest.mark.parametrize("paced", [True, False])
def test_a_fast_step_is_bounded_by_the_rigs_largest_step_not_by_speed_times_dt(
    paced: bool,
) -> None:
    """A 20° correction at Δt = 1/3 s: paced (the paper's law at its period) a step turns at
    most 10°/s x Δt = 3.3°; unpaced (``fast``, whose moves take their travel time) the rig's
    largest step, 5°."""
    rig = KinematicRig([4.0, 4.5, 1.0, 0.0, 0.0, 0.0])
    dt_s = 1.0 / 3.0
    safety = SafetyEnvelope()
    limiter = MoveLimiter(
        hexapod=rig.hexapod,
        safety=safety,
        T_oct_base=rig.T_oct_base,
        dt_s=dt_s,
        q_start=rig.hexapod.q().copy(),
        paced=paced,
    )
    omega_o = np.array([0.0, 0.0, math.radians(20.0)]) / dt_s  # the whole 20° in one step
    _, rotation_deg, scale = limiter.step(rig.true_T_oct_sample(), np.zeros(3), omega_o)
    largest_deg = SF3000_BS.max_speed_deg_s * dt_s if paced else safety.max_step_deg
    assert float(np.linalg.norm(rotation_deg)) == pytest.approx(largest_deg, rel=1e-3)
    assert scale == pytest.approx(largest_deg / 20.0, rel=1e-3)


def _look(*, error: list[float], whole: bool, shift_mm: float) -> tuple[FastPlan, np.ndarray]:
    """A plan after one coarse look with ``error`` whose step moves its cloud (a 1.6 x 1.2 mm
    patch about (4, 4.5) mm) by ``shift_mm`` along x, ``whole`` or not."""
    p = FastPlan(
        patterns=(FULL, lateral_pattern(FULL, 2), COARSE),
        reference_pattern=FULL,
        tol_t_mm=0.005,
        tol_r_deg=0.05,
        regions=True,
    )
    xy = np.stack(np.meshgrid(np.linspace(3.2, 4.8, 9), np.linspace(3.9, 5.1, 7)), -1)
    cloud = np.column_stack([xy.reshape(-1, 2), np.full(63, 1.0)])
    assert p.pattern() == COARSE
    p.see(cloud)
    assert p.update(error, pattern=COARSE) == "running"
    moved = cloud + np.array([shift_mm, 0.0, 0.0])
    p.stepped(whole=whole, points_after_mm=moved)
    return p, moved


def test_a_whole_step_from_a_look_within_reach_is_followed_by_a_window_where_it_goes() -> None:
    """A coarse look 0.3 mm and 3° off (beyond 10x the coarse thresholds, within 100x): after
    a whole step the next scan is a window of the full grid around where the step took the
    cloud, with the margin all round; after a shortened or damped one, or from 1.5 mm and
    12° (beyond 100x), the coarse look again (issue 27: one coarse look fewer where the step
    lands within the window's reach)."""
    p, moved = _look(error=[0.3, 0, 0, 0, 0, 3.0], whole=True, shift_mm=0.3)
    window = p.pattern()
    assert isinstance(window, RegionPattern) and p.is_window(window)
    fp = FastParams()  # along the B-scans (x) a strip of plate farther
    margin = np.array([fp.region_margin_mm + fp.region_plate_margin_mm, fp.region_margin_mm])
    lo, hi = moved[:, :2].min(axis=0) - margin, moved[:, :2].max(axis=0) + margin
    ends = np.add(window.origin_mm, np.array(window.shape[:2]) * FULL.voxel_size_um[0] / 1000)
    assert np.all(np.asarray(window.origin_mm) <= lo + 1e-9) and np.all(ends >= hi - 1e-9)
    assert window.origin_mm[0] > 3.2 - margin[0] + 0.25  # placed after the step, not before
    assert not p.steers_next()  # a window is taken settled
    for error, whole in (([0.3, 0, 0, 0, 0, 3.0], False), ([1.5, 0, 0, 0, 0, 12.0], True)):
        p, _ = _look(error=error, whole=whole, shift_mm=0.3)
        assert p.pattern() == COARSE and p.steers_next()


@pytest.mark.parametrize("error", [[0.9, 0, 0, 0, 0, 3.5], [0.6, 0.3, 0, 0, 0, 5.0]])
def test_a_whole_step_within_the_rigs_largest_step_is_followed_by_a_window(
    error: list[float],
) -> None:
    """A coarse look 0.9 mm and 3.5° off, or 0.67 mm and 5° (the paper's branch and flies
    after their capped steps: beyond 50x the coarse thresholds, within the rig's largest step
    of 1 mm and 5°): a whole step leaves at most 2 sin(δ/2) of it, 35 µm and 0.18° at the
    rig's 2° bound, within the window's 0.4 mm margin, so the next scan is a window where
    the step took the cloud, not a second coarse look (issue 27)."""
    p, _ = _look(error=error, whole=True, shift_mm=0.9)
    window = p.pattern()
    assert isinstance(window, RegionPattern) and p.is_window(window)
    assert not p.steers_next()
