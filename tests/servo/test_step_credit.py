"""The verdict's series may start from a scan beyond tolerance whose step leaves its error
within half the tolerance at the rig's calibration bound (issue 27:
``FastParams.step_credit``): the next scan on the reference's grid, within tolerance itself,
ends it; a step that leaves more (a damped one, as the paper's fly 4 took from 6.2 µm at a
5 µm tolerance; a scan farther off; a poor fit's own gains) or a coarse look starts none."""

from __future__ import annotations

import math

import numpy as np
import pytest
from kits.kinematic import COARSE, FULL

from server.devices.presets import lateral_pattern
from server.servo.step_credit import step_left
from server.servo.strategy import FastParams, FastPlan

TOL = (0.005, 0.05)
CLOUD = np.column_stack([np.full(4, 4.0), np.full(4, 4.5), np.linspace(1.0, 1.3, 4)])


def plan(**kw: object) -> FastPlan:
    return FastPlan(
        patterns=(FULL, lateral_pattern(FULL, 2), COARSE),
        reference_pattern=FULL,
        tol_t_mm=TOL[0],
        tol_r_deg=TOL[1],
        params=FastParams(**kw),  # type: ignore[arg-type]
    )


def near(p: FastPlan) -> None:
    """A coarse look near the goal, then the reference's pattern."""
    p.update([0.004, 0, 0, 0, 0, 0.03], pattern=COARSE)
    p.stepped(whole=True, points_after_mm=CLOUD, shares=(1.0, 1.0))
    assert p.pattern() == FULL


def test_a_dead_beat_step_from_a_scan_near_tolerance_starts_the_series() -> None:
    """A full scan 1.7 tolerances off (8.4 µm, 0.067°, the paper's fly 7's first window),
    then a dead-beat step: it leaves at most 0.035 of it plus the turn times the pivot's
    0.5 mm and the hexapod's 0.5 µm (1.4 µm, 0.002°), so the next full scan within
    tolerance converges, and the verdict says by what."""
    p = plan()
    near(p)
    assert p.update([0.0084, 0, 0, 0, 0, 0.067], pattern=FULL) == "running"
    p.stepped(whole=True, points_after_mm=CLOUD, shares=(1.0, 1.0))
    assert p.update([0.0008, 0, 0, 0, 0, 0.029], pattern=FULL) == "converged"
    assert "after one 8.4 µm, 0.067° off whose step left at most" in p.why
    assert p.why.startswith("1 scan on the reference's pattern")


@pytest.mark.parametrize(
    ("error", "shares", "why"),
    [
        ([0.0062, 0, 0, 0, 0, 0.049], (0.5, 0.5), "a damped step leaves 0.76 of a tolerance"),
        ([0.016, 0, 0, 0, 0, 0.02], (1.0, 1.0), "beyond near_within (3.2 tolerances)"),
        ([0.0084, 0, 0, 0, 0, 0.067], None, "gains that are no share (adaptive)"),
    ],
)
def test_a_step_that_may_leave_more_starts_no_series(
    error: list[float], shares: tuple[float, float] | None, why: str
) -> None:
    """Then two scans each within tolerance make the verdict, as before."""
    p = plan()
    near(p)
    assert p.update(error, pattern=FULL) == "running"
    p.stepped(whole=shares == (1.0, 1.0), points_after_mm=CLOUD, shares=shares)
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "running", why
    p.stepped(whole=True, points_after_mm=CLOUD, shares=(1.0, 1.0))
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "converged"
    assert "2 consecutive scans" in p.why and "whose step left" not in p.why


def test_a_coarse_look_starts_no_series_nor_does_a_credit_without_a_step() -> None:
    """A coarse look 1.2 tolerances off with a dead-beat step never counts (the verdict is
    from the reference's grid only); a full scan beyond tolerance that was not followed by a
    step (the next update came first) gives no credit either."""
    p = plan()
    p.update([0.006, 0, 0, 0, 0, 0.03], pattern=COARSE)
    p.stepped(whole=True, points_after_mm=CLOUD, shares=(1.0, 1.0))
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "running"
    q = plan()
    near(q)
    assert q.update([0.0084, 0, 0, 0, 0, 0.067], pattern=FULL) == "running"
    assert q.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "running"


def test_no_credit_when_switched_off() -> None:
    p = plan(step_credit=False)
    near(p)
    p.update([0.0084, 0, 0, 0, 0, 0.067], pattern=FULL)
    p.stepped(whole=True, points_after_mm=CLOUD, shares=(1.0, 1.0))
    assert p.update([0.0008, 0, 0, 0, 0, 0.029], pattern=FULL) == "running"


def test_what_a_step_leaves_at_the_calibration_bound() -> None:
    """|1 − s e^{iδ}| of the error: 2 sin(δ/2) = 0.0349 for a dead-beat step at δ = 2°,
    0.5004 for a half step; the turn times the pivot's offset and the repeatability on top."""
    left = step_left(0.01, 0.1, shares=(1.0, 1.0), calibration=(2.0, 0.5), repeatability_mm=0.0005)
    dead_beat = 2 * math.sin(math.radians(1.0))
    assert left.left_r_deg == pytest.approx(dead_beat * 0.1)
    turn_mm = math.radians(0.1) * 0.5
    assert left.left_t_mm == pytest.approx(dead_beat * 0.01 + turn_mm + 0.0005)
    half = step_left(0.01, 0.1, shares=(0.5, 0.5), calibration=(2.0, 0.0), repeatability_mm=0.0)
    assert half.left_t_mm == pytest.approx(0.01 * math.sqrt(1.25 - math.cos(math.radians(2.0))))


def test_after_a_credited_window_that_cannot_stand_for_a_full_scan_the_next_is_a_window() -> None:
    """The first window after a coarse look is placed from the coarse cloud (thin parts
    missed: the paper's fly reaches into its margin, so it cannot stand for a full scan): a
    credit from it keeps a window next, placed from its own cloud, not the 2.37 s full scan
    (that one is taken only after a window within tolerance that still cannot stand for it)."""
    p = FastPlan(
        patterns=(FULL, lateral_pattern(FULL, 2), COARSE),
        reference_pattern=FULL,
        tol_t_mm=TOL[0],
        tol_r_deg=TOL[1],
        regions=True,
    )
    xy = np.stack(np.meshgrid(np.linspace(3.2, 4.8, 9), np.linspace(3.9, 5.1, 7)), -1)
    cloud = np.column_stack([xy.reshape(-1, 2), np.full(63, 1.0)])
    p.see(cloud)
    p.update([0.004, 0, 0, 0, 0, 0.03], pattern=COARSE)
    p.stepped(whole=True, points_after_mm=cloud, shares=(1.0, 1.0))
    window = p.pattern()
    assert p.is_window(window)
    p.see(cloud)
    assert p.update([0.0052, 0, 0, 0, 0, 0.078], pattern=window, whole_view=False) == "running"
    p.stepped(whole=True, points_after_mm=cloud, shares=(1.0, 1.0))
    assert p.is_window(p.pattern())
    p.see(cloud)  # within tolerance, but again not standing for a full scan: the full next
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=p.pattern(), whole_view=False) == "running"
    p.stepped(whole=True, points_after_mm=cloud, shares=(1.0, 1.0))
    assert p.pattern() == FULL
    assert p.update([0.001, 0, 0, 0, 0, 0.01], pattern=FULL) == "converged"
