"""A free DoF's bound (issue 24's domain run): the first estimate's probe of the fit along it
gives the width that the bound adds to the reading. The width within 5 % of the best fit
(0-0.5° where the fit was told) was broken by the truth by 0.3-2.4° at the end of converged
runs (the round slab's turn, the lying core's roll: five FALSE verdicts in 200 put-backs);
the width is the valley's (the fit within ``VALLEY`` of its best), never under the finest
step."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation.free_reading import (
    _ROLL_STEPS_DEG,
    UNTOLD_ROLL_DEG,
    VALLEY,
    _probe,
)
from server.estimation.observability import FreeDof, Observability


class _Profile:
    """A stand-in reference whose fit along the DoF is ``fit(offset_deg)``."""

    T_oct_sample = np.eye(4)

    def __init__(self, fit) -> None:
        self._fit = fit
        self._offsets = iter([0.0, *_ROLL_STEPS_DEG, *(-s for s in _ROLL_STEPS_DEG)])

    def start_residual_mm(self, X: np.ndarray) -> float:
        return float(self._fit(next(self._offsets)))


def _turn_about_e3() -> Observability:
    dof = FreeDof(
        direction=np.r_[0.0, 0, 0, 0, 0, 1],
        ratio=0.0005,
        rotation=True,
        axis=np.array([0.0, 0.0, 1.0]),
        point_mm=np.zeros(3),
        sample_axis=2,
    )
    return Observability(ratios=np.linspace(0.0005, 1, 6), length_mm=1.0, free=(dof,))


@pytest.mark.parametrize(
    ("fit", "width_deg"),
    [
        # The round slab's valley: within 5 % to ±0.5°, within 1.2x to ±1° (its trial 134).
        (lambda a: 0.91e-3 * (1.0 + 0.2 * a**2), 1.0),
        # A sharp one: no probed neighbour within 5 % (a width of 0 before), 1.2x at ±0.5°.
        (lambda a: 1e-3 * (1.0 + 0.1 * min(abs(a), 1.0) / 0.25 + (abs(a) > 0.6)), 0.5),
        # Sharper still: beyond 1.2x at the finest step: the step is the width.
        (lambda a: 1e-3 * (1.0 + (a != 0.0)), _ROLL_STEPS_DEG[0]),
    ],
)
def test_a_told_dofs_width_is_its_valleys_never_under_the_finest_step(fit, width_deg) -> None:
    obs = _turn_about_e3()
    reading = _probe(
        _Profile(fit),
        obs,
        np.zeros((10, 3)),
        T=np.eye(4),
        sizes=np.zeros(1),  # type: ignore[arg-type]
    )
    assert reading.resolved == (True,)
    assert reading.widths[0] == pytest.approx(width_deg)
    assert reading.bounds()[0] >= width_deg


def test_an_untold_dofs_width_stays_its_valleys() -> None:
    flat = lambda a: 1e-3 * (1.0 + 0.05 * np.sin(a))  # noqa: E731  # a ±5 % wander
    reading = _probe(
        _Profile(flat), _turn_about_e3(), np.zeros((10, 3)), T=np.eye(4), sizes=np.zeros(1)
    )  # type: ignore[arg-type]
    assert reading.resolved == (False,)
    assert reading.widths[0] >= 128.0 and VALLEY > 1.05


def test_an_untold_rolls_bound_is_any_angle_whatever_its_valley() -> None:
    """A valley wider than ``RESOLVED_DEG`` but not flat (the fit within 1.2x to ±16°, beyond
    it 1.3x: the turned domain run's standing core 40, its first view 3 mm and 28° off the
    reference's) is untold, and its bound any angle: on the code before ±16° plus the read,
    and the truth 28° off broke it (a FALSE verdict)."""
    valley = lambda a: 1e-3 * (1.0 + 0.3 * (abs(a) >= 32.0))  # noqa: E731
    reading = _probe(
        _Profile(valley), _turn_about_e3(), np.zeros((10, 3)), T=np.eye(4), sizes=np.zeros(1)
    )  # type: ignore[arg-type]
    assert reading.resolved == (False,)
    assert reading.widths[0] == UNTOLD_ROLL_DEG
    assert reading.bounds()[0] >= 180.0 and "any angle" in reading.words()
