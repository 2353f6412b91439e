"""The checks a hexapod driver makes before it moves, in one place and in one set of words:
the simulator and the PI driver call these, so a move is refused the same way by both.

In this order (the same in both drivers):

1. A malformed target (not 6 finite axis values, not 3 finite numbers for a translation or
   a rotation, a step that is not a positive time) is a ``ValueError``: nothing changes.
2. A twist over a speed limit is refused (``twist_step``): the hexapod faults and raises
   ``HexapodLimitError``; it did not move.
3. A faulted or unconfigured hexapod refuses (``Lifecycle.check``): "hexapod is faulted
   (why); clear_fault() first".
4. A target outside the travel is refused as 2. (``refuse_outside_travel``: the simulator's
   own check; a PI controller checks its TMN/TMX itself and answers error 7, which the PI
   driver words through ``refuse`` too, with PI's code).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NoReturn

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import DeviceError, HexapodLimitError, HexapodLimits
from server.devices.lifecycle import STOPPED_BY_OPERATOR, Lifecycle
from server.geometry.hexapod_pose import q_after_pivot_move, twist_displacement, vector3
from server.geometry.transforms import FloatArray

AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
UNITS: tuple[str, ...] = ("mm", "mm", "mm", "°", "°", "°")
#: What every refused move adds to its reason.
NOT_MOVED = "the hexapod did not move and is faulted until clear_fault()"
#: What a move that a stop cut short raises (with HexapodFaultError).
INTERRUPTED = f"move interrupted: {STOPPED_BY_OPERATOR}"
#: Slack on the travel limits for a target computed in floating point (1 nm, 1 n°).
TRAVEL_SLACK = 1e-9


def axis_values(values: npt.ArrayLike, label: str = "q") -> FloatArray:
    """``values`` as 6 finite axis values (X, Y, Z mm, U, V, W deg), or ValueError."""
    qa = np.asarray(values, dtype=np.float64)
    if qa.shape != (6,) or not np.all(np.isfinite(qa)):
        raise ValueError(
            f"{label} must be 6 finite numbers (X, Y, Z mm, U, V, W deg), got {values!r}"
        )
    return qa


def relative_target(
    q: npt.ArrayLike,
    *,
    translation_mm: npt.ArrayLike,
    rotation_deg: npt.ArrayLike,
    pivot_mm: npt.ArrayLike,
) -> FloatArray:
    """The axis positions of the port's relative move from ``q``: the pivot displaced by
    ``translation_mm`` and the platform turned by the θu vector ``rotation_deg`` about it,
    both in the base frame (ValueError for a malformed one)."""
    return q_after_pivot_move(
        q,
        translation_mm=vector3(translation_mm, "translation_mm"),
        rotation_deg=vector3(rotation_deg, "rotation_deg"),
        pivot_mm=pivot_mm,
    )


def refuse(
    life: Lifecycle, why: str, *, error: Callable[[str], DeviceError] = HexapodLimitError
) -> NoReturn:
    """Fault the hexapod (the first cause is kept) and raise ``error``; it has not moved."""
    message = f"{why}; {NOT_MOVED}"
    life.fail(message)
    raise error(message)


def twist_step(
    life: Lifecycle,
    limits: HexapodLimits,
    *,
    v_mm_s: npt.ArrayLike,
    omega_deg_s: npt.ArrayLike,
    dt_s: float,
    error: Callable[[str], DeviceError] = HexapodLimitError,
) -> tuple[FloatArray, FloatArray]:
    """The relative move (translation mm, θu deg) of the pivot twist (v, ω) over ``dt_s``;
    over a speed limit it is refused (``refuse``)."""
    t, r, excess = twist_displacement(
        v_mm_s=v_mm_s,
        omega_deg_s=omega_deg_s,
        dt_s=dt_s,
        max_speed_mm_s=limits.max_speed_mm_s,
        max_speed_deg_s=limits.max_speed_deg_s,
    )
    if excess is not None:
        refuse(life, excess, error=error)
    return t, r


def outside_travel(q: npt.ArrayLike, limits: HexapodLimits) -> str | None:
    """Each axis of ``q`` outside its travel in words ("axis Z target 7.0000 mm is outside
    its range [-6.35, 6.35] mm"), joined; None when ``q`` is within it."""
    qa = np.asarray(q, dtype=np.float64)
    lo, hi = np.asarray(limits.q_min), np.asarray(limits.q_max)
    words = [
        f"axis {AXES[k]} target {qa[k]:.4f} {UNITS[k]} is outside its range "
        f"[{lo[k]:g}, {hi[k]:g}] {UNITS[k]}"
        for k in range(6)
        if not lo[k] - TRAVEL_SLACK <= qa[k] <= hi[k] + TRAVEL_SLACK
    ]
    return "; ".join(words) or None


def refuse_outside_travel(life: Lifecycle, q: npt.ArrayLike, limits: HexapodLimits) -> None:
    """Refuse (``refuse``) a target ``q`` outside the travel."""
    why = outside_travel(q, limits)
    if why is not None:
        refuse(life, why)
