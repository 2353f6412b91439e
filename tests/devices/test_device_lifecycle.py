"""One device lifecycle, declared once (issue 25): ``server.devices.lifecycle`` keeps every
driver's state, and each driver reports the same ``DeviceState`` through the same sequence
(connect, move or acquire, stop, clear, close). Before: each driver kept flags of its own
(``connected`` properties, ``_fault`` strings, ``_moving``) and no port had a ``state``; the
simulator overwrote a fault with a later refusal where the PI driver kept the first cause."""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from kits import fake_pyspectralradar as fake

from server.devices.files import replay as replay_module
from server.devices.files.readers import write_oct_file
from server.devices.files.replay import ReplayScanner
from server.devices.interfaces import (
    DeviceError,
    DeviceState,
    Hexapod,
    HexapodFaultError,
    HexapodLimitError,
    OctScanner,
    Volume,
)
from server.devices.lifecycle import STOPPED_BY_OPERATOR, Lifecycle, LifecycleError
from server.devices.pi.emulator import GcsEmulator
from server.devices.pi.hexapod import PiHexapod
from server.devices.presets import lateral_pattern
from server.devices.sim.hexapod import SimulatedHexapod
from server.devices.sim.rig import SimulatedRig
from server.devices.thorlabs.spectralradar import ThorlabsScanner

S = DeviceState
_NOW = dt.datetime(2024, 1, 2, tzinfo=dt.UTC)


def _wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.002)


# --- the lifecycle itself ---------------------------------------------------------------------


def test_the_ladder_is_checked_one_step_at_a_time() -> None:
    life = Lifecycle(device="hexapod", not_ready="the hexapod is not connected")
    assert (life.state, life.connected, life.fault) == (S.DISCONNECTED, False, None)
    with pytest.raises(DeviceError, match=r"^the hexapod is not connected$"):
        life.begin()
    with pytest.raises(LifecycleError):  # no start-up without a link
        life.configuring()
    life.linked()
    assert (life.state, life.connected) == (S.CONNECTED, True)
    with pytest.raises(DeviceError, match="not connected"):  # not configured yet
        life.check()
    life.configuring()
    life.configured()
    assert life.state is S.READY
    token = life.begin()
    assert life.state is S.ACTIVE
    life.end(token)
    life.end(token)  # once is enough: a second end is nothing
    assert life.state is S.READY
    life.unlinked(forget=True)
    assert (life.state, life.connected) == (S.DISCONNECTED, False)
    life.linked()
    assert life.state is S.CONNECTED  # closed for good: a new start-up is due


def test_a_fault_overlays_the_link_keeps_its_first_cause_and_names_a_lost_link_first() -> None:
    life = Lifecycle(device="hexapod", not_ready="-", ready=True, refuse=HexapodFaultError)
    life.fail("axis Z is out of range")
    life.fail("a later refusal")
    life.stop()
    assert (life.state, life.connected) == (S.FAULTED, True)
    assert life.fault == "axis Z is out of range"
    with pytest.raises(
        HexapodFaultError, match=r"^hexapod is faulted \(axis Z is out of range\); clear_fault"
    ):
        life.begin()
    life.lose_link("lost the connection")
    life.lose_link("lost the connection; reconnected")  # the latest words, the first instant
    assert life.link_fault is not None and life.fault is not None
    assert life.link_fault.startswith("lost the connection; reconnected (the link was lost at ")
    assert life.fault == f"{life.link_fault}; then axis Z is out of range"
    life.unlinked()
    assert (life.state, life.connected) == (S.FAULTED, False)
    life.linked()  # a reconnect: the configuration is kept
    life.clear()
    assert (life.state, life.fault, life.stop_requested) == (S.READY, None, False)


def test_a_stop_ends_every_activity_at_its_own_instant() -> None:
    life = Lifecycle(device="scanner", not_ready="-", ready=True)
    first, second = life.begin(), life.begin()
    assert life.state is S.ACTIVE
    life.end(first)
    assert life.state is S.ACTIVE  # the other one still runs
    life.stop()
    assert (life.state, life.fault, life.stop_requested) == (S.FAULTED, STOPPED_BY_OPERATOR, True)
    life.clear()
    assert life.state is S.READY  # nothing left in progress after the stop
    life.end(second)
    assert life.state is S.READY


# --- the two hexapods: connect, move, stop, clear ---------------------------------------------


@pytest.fixture(params=["simulated", "pi"])
def hexapod(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A hexapod whose 20 mm move takes a while: the simulator in real time (2 s), the PI
    driver on the emulator (0.2 s); the PI one not connected yet."""
    if request.param == "simulated":
        yield SimulatedHexapod(realtime=True, slice_s=0.005)
        return
    with GcsEmulator(hexapod=SimulatedHexapod(), time_scale=0.1) as emu:
        pi = PiHexapod(host="127.0.0.1", port=emu.port, timeout_s=1.0)
        yield pi
        pi.close()
        assert (pi.state, pi.connected) == (S.DISCONNECTED, False)


def test_each_hexapod_reports_the_same_states_through_connect_move_stop_clear(hexapod) -> None:
    if isinstance(hexapod, PiHexapod):
        assert (hexapod.state, hexapod.connected) == (S.DISCONNECTED, False)
        hexapod.connect()
    assert isinstance(hexapod, Hexapod)
    seen = [hexapod.state]  # connected and configured
    errors: list[BaseException] = []

    def move() -> None:
        try:
            hexapod.move_absolute([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        except BaseException as exc:
            errors.append(exc)

    mover = threading.Thread(target=move)
    mover.start()
    _wait_until(lambda: hexapod.state is S.ACTIVE)
    seen.append(hexapod.state)
    report = hexapod.stop()
    seen.append(hexapod.state)
    mover.join(timeout=5.0)
    assert not mover.is_alive()
    seen.append(hexapod.state)
    assert report.confirmed and isinstance(errors[0], HexapodFaultError)
    assert (hexapod.fault, hexapod.connected) == (STOPPED_BY_OPERATOR, True)
    hexapod.clear_fault()
    seen.append(hexapod.state)
    assert seen == [S.READY, S.ACTIVE, S.FAULTED, S.FAULTED, S.READY]
    hexapod.move_absolute([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert (hexapod.state, hexapod.fault) == (S.READY, None)


def test_both_hexapods_refuse_alike_and_keep_the_first_cause(hexapod) -> None:
    """The shared checks: a move on a faulted hexapod, and a twist over the speed limit on a
    faulted one, in the same words from both drivers; the stop stays the named cause (the
    simulator used to overwrite it with the refusal)."""
    if isinstance(hexapod, PiHexapod):
        hexapod.connect()
    hexapod.stop()
    with pytest.raises(HexapodFaultError) as faulted:
        hexapod.move_absolute(np.zeros(6))
    assert str(faulted.value) == "hexapod is faulted (stopped by operator); clear_fault() first"
    with pytest.raises(HexapodLimitError) as refused:
        hexapod.move_twist(v_mm_s=[20.0, 0.0, 0.0], omega_deg_s=[0.0, 0.0, 0.0], dt_s=0.1)
    assert str(refused.value) == (
        "linear speed 20 mm/s exceeds the limit 10 mm/s; the hexapod did not move and is "
        "faulted until clear_fault()"
    )
    assert (hexapod.state, hexapod.fault) == (S.FAULTED, STOPPED_BY_OPERATOR)
    with pytest.raises(ValueError, match=r"^q must be 6 finite numbers \(X, Y, Z mm"):
        hexapod.move_absolute([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    hexapod.clear_fault()
    assert hexapod.state is S.READY


def test_a_pi_link_lost_for_good_is_a_fault_without_a_link() -> None:
    emu = GcsEmulator(hexapod=SimulatedHexapod(), time_scale=0.02)
    pi = PiHexapod(host="127.0.0.1", port=emu.start(), timeout_s=0.5)
    pi.connect()
    emu.stop()  # the controller is gone
    assert not pi.stop().confirmed
    assert (pi.state, pi.connected) == (S.FAULTED, False)
    link = pi.link_fault
    assert link is not None and pi.fault == f"{link}; then {STOPPED_BY_OPERATOR}"  # named first
    with pytest.raises(HexapodFaultError):
        pi.clear_fault()
    assert pi.state is S.FAULTED


# --- the scanners: connect, acquire, a failed acquisition, close ------------------------------


def _rig_scanner(monkeypatch: pytest.MonkeyPatch, seen: list[DeviceState], *, pattern: bool):
    rig = SimulatedRig(preset="quarter", seed=1)
    scanner = rig.scanner
    bodies = rig.bodies_in_oct

    def spy() -> Any:  # the scanner casts its rays against the scene now
        seen.append(scanner.state)
        return bodies()

    monkeypatch.setattr(rig, "bodies_in_oct", spy)
    coarse = lateral_pattern(scanner.preset, 4)
    acquire = (lambda: scanner.acquire_pattern(coarse)) if pattern else scanner.acquire

    def fail() -> None:
        with pytest.raises(ValueError, match="this scanner takes the patterns"):
            scanner.acquire_pattern(lateral_pattern(scanner.preset, 3))  # not one it takes

    return scanner, acquire, fail


def _replay(monkeypatch: pytest.MonkeyPatch, seen: list[DeviceState], tmp_path: Path):
    for i in range(2):
        data = np.full((4, 3, 5), 10 * (i + 1), dtype=np.uint8)
        write_oct_file(tmp_path / f"{i:04d}.oct", Volume(data, (10.0, 10.0, 3.0), _NOW))
    scanner = ReplayScanner(folder=tmp_path)
    read = replay_module.read_volume

    def spy(path: Path, **kw: Any) -> Volume:
        seen.append(scanner.state)
        return read(path, **kw)

    monkeypatch.setattr(replay_module, "read_volume", spy)
    scanner.acquire()  # the first volume was read when it opened

    def fail() -> None:
        with pytest.raises(DeviceError, match="no more recorded volumes"):
            scanner.acquire()

    return scanner, scanner.acquire, fail


def _thorlabs(monkeypatch: pytest.MonkeyPatch, seen: list[DeviceState]):
    fake.install(monkeypatch)
    scanner = ThorlabsScanner(fov_mm=(2.0, 1.5, 0.0553), shape=(8, 5, 16))
    assert (scanner.state, scanner.connected) == (S.DISCONNECTED, False)
    scanner.connect()
    get_raw_data = fake._Acquisition.get_raw_data

    def spy(self: Any, buffer: Any) -> None:
        seen.append(scanner.state)
        get_raw_data(self, buffer)

    monkeypatch.setattr(fake._Acquisition, "get_raw_data", spy)

    def fail() -> None:
        fake.STATE["fail_start"] = True
        with pytest.raises(DeviceError, match="acquisition failed"):
            scanner.acquire()
        fake.STATE["fail_start"] = False

    return scanner, scanner.acquire, fail


@pytest.mark.parametrize("driver", ["simulated", "simulated pattern", "replay", "thorlabs"])
def test_each_scanner_reports_the_same_states_through_connect_acquire_fail_close(
    driver: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    seen: list[DeviceState] = []
    if driver.startswith("simulated"):
        scanner, acquire, fail = _rig_scanner(monkeypatch, seen, pattern="pattern" in driver)
    elif driver == "replay":
        scanner, acquire, fail = _replay(monkeypatch, seen, tmp_path)
    else:
        scanner, acquire, fail = _thorlabs(monkeypatch, seen)
    assert isinstance(scanner, OctScanner)
    states = [scanner.state]  # connected and configured
    acquire()
    states += [seen[-1], scanner.state]  # during the acquisition, after it
    fail()  # a failed acquisition is reported, not latched: the next one may succeed
    states.append(scanner.state)
    scanner.close()
    states.append(scanner.state)
    assert states == [S.READY, S.ACTIVE, S.READY, S.READY, S.DISCONNECTED]
    assert not scanner.connected and scanner.fault is None
    if driver != "thorlabs":  # a closed Thorlabs scanner opens again on its next acquisition
        with pytest.raises(DeviceError, match="closed"):
            acquire()
