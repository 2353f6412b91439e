"""The steps of the PI driver's start-up on a fresh connection (``PiHexapod.connect``, after
its ``#24`` and ``#5``), in this order: the axes are there, servo on for X Y Z U V W (``SVO``)
and reference if ``FRF?`` says the hexapod is not (``FRF``, then ``#7``/``FRF?`` until done),
the pivot (``SPI``, only while U = V = W = 0), the system velocity (``VLS``) and the travel
limits (``TMN?``/``TMX?``). Each raises PiDeviceError / PiFaultError (PI's own errors pass
through) when it fails."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from server.devices.interfaces import HexapodLimits, axis_tuple
from server.devices.pi.gcs import PiDeviceError, PiFaultError, pi_error
from server.devices.pi.link import AXES
from server.geometry.transforms import FloatArray

if TYPE_CHECKING:
    from pipython import GCSDevice


def check_axes(device: GCSDevice, *, idn: str) -> None:
    """The controller (``idn``: its ``*IDN?``) has X, Y, Z, U, V and W."""
    missing = [a for a in AXES if a not in device.axes]
    if missing:
        raise pi_error(PiDeviceError, f"the controller ({idn}) has no axes {missing}")


def servo_on_and_reference(
    device: GCSDevice, *, reference: bool, poll_s: float, timeout_s: float
) -> None:
    """Servo on; an unreferenced hexapod is referenced (``reference``; ``FRF`` moves it,
    within ``timeout_s``) or refused."""
    device.SVO(list(AXES), [True] * 6)
    if not all(device.qFRF(list(AXES)).values()):
        if not reference:
            raise pi_error(
                PiFaultError,
                "the hexapod is not referenced: connect with reference=True "
                "(FRF moves it to its reference position) or reference it in PIMikroMove",
            )
        device.FRF(list(AXES))
        _wait_referenced(device, poll_s=poll_s, timeout_s=timeout_s)


def _wait_referenced(device: GCSDevice, *, poll_s: float, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not (device.IsControllerReady() and all(device.qFRF(list(AXES)).values())):
        if time.monotonic() > deadline:
            raise pi_error(
                PiFaultError,
                f"the hexapod did not finish referencing within {timeout_s:g} s",
            )
        time.sleep(poll_s)


def set_pivot(device: GCSDevice, pivot_mm: FloatArray) -> FloatArray:
    """``SPI`` unless the controller holds ``pivot_mm`` (R, S, T) already; the pivot it
    holds then."""
    pivot = device.qSPI()
    current = np.array([float(v) for v in pivot.values()][:3])
    if not np.allclose(current, pivot_mm, atol=1e-6):
        device.SPI(list(pivot)[:3], [float(v) for v in pivot_mm])
        current = np.array([float(v) for v in device.qSPI().values()][:3])
    return current


def read_limits(device: GCSDevice, *, velocity_mm_s: float | None) -> HexapodLimits:
    """``VLS`` (unless None), then the travel (``TMN?``/``TMX?``) and the velocity
    (``VLS?``)."""
    if velocity_mm_s is not None:
        device.VLS(float(velocity_mm_s))
    velocity = float(device.qVLS())
    q_min, q_max = device.qTMN(list(AXES)), device.qTMX(list(AXES))
    return HexapodLimits(
        q_min=axis_tuple(q_min[a] for a in AXES),
        q_max=axis_tuple(q_max[a] for a in AXES),
        # VLS is the system velocity: of the pivot in mm/s, of a rotation in deg/s.
        max_speed_mm_s=velocity,
        max_speed_deg_s=velocity,
    )
