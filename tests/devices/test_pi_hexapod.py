"""The PI hexapod driver: PI's real ``pipython`` client against the GCS loopback emulator
(connect, reference, move, read back, limits, halt, a lost connection), and a closed-loop
repositioning through it on the simulated rig."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from kits.api_testkit import NEAR_POSE, REFERENCE_POSE
from pipython import GCSDevice, pitools
from pipython.pidevice.interfaces.pisocket import PISocket

from server.devices.interfaces import Hexapod, HexapodFaultError, HexapodLimitError
from server.devices.pi.emulator import GcsEmulator
from server.devices.pi.hexapod import PiDeviceError, PiFaultError, PiHexapod, PiLimitError
from server.devices.sim.hexapod import SF3000_BS, HexapodProfile, SimulatedHexapod
from server.devices.sim.rig import SimulatedRig
from server.estimation.segmentation import SegmentationParams
from server.geometry.hexapod_pose import T_from_q
from server.geometry.transforms import pose_error, theta_u
from server.servo.loop import ServoLoop, ServoParams, platform_plane_hint
from server.servo.session import build_reference

FAST = 0.02  # emulator time scale: a 10 mm move takes 20 ms instead of 1 s


@pytest.fixture
def sim() -> SimulatedHexapod:
    hexapod = SimulatedHexapod(seed=4)
    hexapod.move_absolute([1.0, 2.0, 0.5, 1.0, 2.0, 3.0])  # where it was left: not referenced
    return hexapod


@pytest.fixture
def emulator(sim: SimulatedHexapod) -> Iterator[GcsEmulator]:
    with GcsEmulator(hexapod=sim, time_scale=FAST) as emu:
        yield emu


@pytest.fixture
def pi(emulator: GcsEmulator) -> Iterator[PiHexapod]:
    hexapod = PiHexapod(host="127.0.0.1", port=emulator.port, timeout_s=1.0)
    hexapod.connect()
    yield hexapod
    hexapod.close()


def _move_in_thread(fn, *args, **kw) -> tuple[threading.Thread, list[BaseException], list[float]]:
    errors: list[BaseException] = []
    took: list[float] = []

    def run() -> None:
        t0 = time.monotonic()
        try:
            fn(*args, **kw)
        except BaseException as exc:  # handed to the test
            errors.append(exc)
        took.append(time.monotonic() - t0)

    thread = threading.Thread(target=run)
    thread.start()
    return thread, errors, took


def _wait_until(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.002)


# --- connect, reference, limits ---------------------------------------------------------------


def test_connect_references_and_reads_the_limits(
    pi: PiHexapod, emulator: GcsEmulator, sim: SimulatedHexapod
) -> None:
    assert isinstance(pi, Hexapod)
    assert pi.connected and pi.simulated and pi.fault is None
    assert "C-887" in pi.idn
    # FRF took the hexapod to its reference position: the physical model is there too.
    np.testing.assert_array_equal(pi.q(), np.zeros(6))
    np.testing.assert_array_equal(sim.q(), np.zeros(6))
    assert pi.limits == SF3000_BS.limits  # TMN? / TMX?, and VLS? as the speeds
    sent = list(emulator.received)
    for command in ("SVO X 1 Y 1 Z 1 U 1 V 1 W 1", "FRF X Y Z U V W", "TMN? X Y Z U V W"):
        assert command in sent
    assert "#7" in sent  # waited for the controller to be ready after FRF


def test_an_unreferenced_hexapod_is_refused_without_reference(emulator: GcsEmulator) -> None:
    hexapod = PiHexapod(host="127.0.0.1", port=emulator.port, reference=False)
    with pytest.raises(PiFaultError, match="not referenced"):
        hexapod.connect()
    assert not hexapod.connected
    assert "FRF X Y Z U V W" not in emulator.received


def test_start_up_errors_carry_pis_code_and_message(emulator: GcsEmulator) -> None:
    too_fast = PiHexapod(host="127.0.0.1", port=emulator.port, velocity_mm_s=50.0)
    with pytest.raises(PiDeviceError) as info:
        too_fast.connect()
    assert (info.value.code, info.value.pi_message) == (17, "Parameter out of range")
    assert "error 17, 'Parameter out of range'" in str(info.value)


def test_nobody_listening_is_a_fault_not_a_hang() -> None:
    with GcsEmulator() as emu:
        port = emu.port
    t0 = time.monotonic()
    with pytest.raises(PiFaultError, match="cannot connect"):
        PiHexapod(host="127.0.0.1", port=port, timeout_s=1.0).connect()
    assert time.monotonic() - t0 < 2.0


# pipython's own PISocket closes its socket twice (in close() and again in __del__).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_pis_own_start_up_runs_against_the_emulator(emulator: GcsEmulator) -> None:
    """pipython's pitools.startup (what PI's examples call), on a plain PISocket."""
    with GCSDevice(gateway=PISocket("127.0.0.1", emulator.port)) as device:
        pitools.startup(device, refmodes="FRF", servostates=True)
        assert all(device.qFRF().values()) and all(device.qSVO().values())
        device.MOV("X", 0.5)
        pitools.waitontarget(device, timeout=5, polldelay=0.005)
        assert device.qPOS("X")["X"] == pytest.approx(0.5)
    assert "HLP?" in emulator.received  # pipython learns the commands from the help text


# --- moves --------------------------------------------------------------------------------------


def test_moves_and_reads_back(pi: PiHexapod, sim: SimulatedHexapod) -> None:
    target = np.array([1.2, -0.8, 0.3, 1.5, -2.0, 4.0])
    pi.move_absolute(target)
    np.testing.assert_allclose(pi.q(), target, atol=1e-6)
    np.testing.assert_allclose(sim.q(), target, atol=SF3000_BS.resolution_deg)
    np.testing.assert_allclose(pi.T_base_platform(), T_from_q(pi.q()), atol=1e-12)
    pi.move_axes_relative([0.5, 0.0, 0.0, 0.0, 0.0, -1.0])  # MVR adds to the target
    np.testing.assert_allclose(pi.q(), target + np.array([0.5, 0, 0, 0, 0, -1.0]), atol=1e-6)


def test_relative_move_turns_about_the_pivot_like_the_simulator() -> None:
    profile = HexapodProfile(pivot_mm=(0.0, 0.0, 2.0))
    with GcsEmulator(hexapod=SimulatedHexapod(seed=2), time_scale=FAST) as emu:
        pi = PiHexapod(host="127.0.0.1", port=emu.port, pivot_mm=profile.pivot_mm)
        pi.connect()
        assert "SPI R 0 S 0 T 2" in emu.received  # PI's pivot coordinates R, S, T
        np.testing.assert_array_equal(emu.hexapod.pivot_mm, [0.0, 0.0, 2.0])
        twin = SimulatedHexapod(profile=profile, seed=2)
        for hexapod in (pi, twin):
            hexapod.move_absolute([0.5, 1.0, -0.2, 1.0, -0.5, 2.0])
            T0, p0 = hexapod.T_base_platform(), hexapod.pivot_in_base_mm()
            hexapod.move_relative(translation_mm=[0.3, -0.2, 0.1], rotation_deg=[0.5, 1.0, -2.0])
            np.testing.assert_allclose(hexapod.pivot_in_base_mm() - p0, [0.3, -0.2, 0.1], atol=1e-3)
            R_move = hexapod.T_base_platform()[:3, :3] @ T0[:3, :3].T
            np.testing.assert_allclose(np.rad2deg(theta_u(R_move)), [0.5, 1.0, -2.0], atol=2e-3)
        np.testing.assert_allclose(pi.q(), twin.q(), atol=SF3000_BS.resolution_deg)
        # The pivot can only move while U = V = W = 0: PI's error 9.
        other = PiHexapod(host="127.0.0.1", port=emu.port, pivot_mm=(0.0, 0.0, 1.0))
        with pytest.raises(PiLimitError) as info:
            other.connect()
        assert (info.value.code, info.value.pi_message) == (
            9,
            "Attempt to set pivot point while U,V and W not all 0",
        )
        np.testing.assert_array_equal(emu.hexapod.pivot_mm, [0.0, 0.0, 2.0])
        pi.close()


def test_a_limit_is_pis_error_7_and_nothing_moves(pi: PiHexapod, emulator: GcsEmulator) -> None:
    pi.move_absolute([1.0, 0.0, 0.0, 0.0, 0.0, 29.0])
    before = pi.q()
    with pytest.raises(HexapodLimitError) as info:
        pi.move_relative(translation_mm=[0.0, 0.0, 0.0], rotation_deg=[0.0, 0.0, 2.0])  # W 31°
    assert isinstance(info.value, PiLimitError)
    assert (info.value.code, info.value.pi_message) == (7, "Position out of limits")
    assert "error 7" in str(info.value) and "Position out of limits" in str(info.value)
    np.testing.assert_array_equal(pi.q(), before)
    assert not emulator.moving
    # Faulted until cleared, as the simulator.
    assert pi.fault is not None
    with pytest.raises(HexapodFaultError, match="clear_fault"):
        pi.move_absolute(np.zeros(6))
    pi.clear_fault()
    pi.move_absolute(np.zeros(6))
    np.testing.assert_array_equal(pi.q(), np.zeros(6))


def test_a_twist_over_the_speed_limit_is_refused(pi: PiHexapod, emulator: GcsEmulator) -> None:
    n = len(emulator.received)
    with pytest.raises(PiLimitError, match="linear speed"):
        pi.move_twist(v_mm_s=[20.0, 0.0, 0.0], omega_deg_s=[0.0, 0.0, 0.0], dt_s=0.1)
    assert not any(c.startswith("MOV") for c in list(emulator.received)[n:])
    pi.clear_fault()
    pi.move_twist(v_mm_s=[2.0, 0.0, 0.0], omega_deg_s=[0.0, 0.0, 1.0], dt_s=0.5)
    np.testing.assert_allclose(pi.pivot_in_base_mm(), [1.0, 0.0, 0.0], atol=1e-6)


# --- halt, stop, a lost connection ------------------------------------------------------------


@pytest.mark.parametrize("how", ["stop", "halt"])
def test_halt_mid_move(how: str, sim: SimulatedHexapod) -> None:
    with GcsEmulator(hexapod=sim, time_scale=0.1) as emu:  # 20 mm: 0.2 s of travel
        pi = PiHexapod(host="127.0.0.1", port=emu.port, timeout_s=1.0)
        pi.connect()
        thread, errors, took = _move_in_thread(pi.move_absolute, [20.0, 0, 0, 0, 0, 0])
        _wait_until(lambda: emu.moving)
        time.sleep(0.05)
        getattr(pi, how)()  # #24 or HLT
        thread.join(timeout=5.0)
        assert not thread.is_alive()
        assert isinstance(errors[0], PiFaultError) and "stopped by operator" in str(errors[0])
        assert took[0] < 1.0
        x = pi.q()[0]
        assert 0.0 < x < 20.0  # halted on the way
        assert sim.q()[0] == pytest.approx(x, abs=1e-3)  # the platform is where it reports
        assert not emu.moving
        assert pi.fault == "stopped by operator"
        assert {"stop": "#24", "halt": "HLT X Y Z U V W"}[how] in emu.received
        pi.clear_fault()
        pi.move_absolute(np.zeros(6))
        np.testing.assert_array_equal(pi.q(), np.zeros(6))
        pi.close()


def test_a_lost_link_mid_move_is_answered_by_a_reconnect_and_a_stop(sim: SimulatedHexapod) -> None:
    """The cable pulled mid-move: a C-887 finishes its move when its host goes away, so the
    driver reconnects at once, sends #24 as its first byte and reads the motion state. The
    move's error and the kept fault say so; a later stop does not overwrite the lost link;
    clear_fault() (the controller reports no motion) lets it move again. Before: the move said
    'the hexapod's state is unknown', nothing halted it, and a stop was a no-op."""
    with GcsEmulator(hexapod=sim, time_scale=0.1) as emu:  # 20 mm: 0.2 s of travel
        pi = PiHexapod(host="127.0.0.1", port=emu.port, timeout_s=0.5)
        pi.connect()
        thread, errors, _ = _move_in_thread(pi.move_absolute, [20.0, 0, 0, 0, 0, 0])
        _wait_until(lambda: emu.moving)
        t_lost = time.monotonic()
        sent_before = len(emu.received)
        emu.drop_connections()  # the cable is pulled
        thread.join(timeout=10.0)
        assert not thread.is_alive(), "the move hung"
        # Measured here: ~0.01 s; generous for a loaded 2-core machine.
        assert time.monotonic() - t_lost < 2.0
        assert isinstance(errors[0], PiFaultError)
        words = str(errors[0])
        assert "lost the connection" in words and "reconnected and halted it" in words, words
        assert "#24" in list(emu.received)[sent_before:]  # the stop went out on the new link
        assert not emu.moving and pi.connected
        x = pi.q()[0]
        assert 0.0 < x < 20.0  # halted on the way, and the platform is where it reports
        assert sim.q()[0] == pytest.approx(x, abs=1e-3)
        report = pi.stop()  # a later e-stop: confirmed, and the lost link stays named first
        assert report.confirmed and report.q is not None
        assert report.q[0] == pytest.approx(x, abs=1e-3)
        assert pi.fault is not None and pi.fault.startswith("lost the connection")
        assert "stopped by operator" in pi.fault
        with pytest.raises(HexapodFaultError, match="lost the connection"):
            pi.move_absolute(np.zeros(6))
        pi.clear_fault()
        assert pi.fault is None and pi.link_fault is None
        pi.move_absolute(np.zeros(6))
        np.testing.assert_array_equal(pi.q(), np.zeros(6))
        pi.close()


def test_a_silent_controller_mid_move_is_an_unconfirmed_halt(sim: SimulatedHexapod) -> None:
    """The controller hangs mid-move (reads commands, answers nothing, acts on none): the
    move fails within its timeout, the driver cannot confirm any halt and says the hexapod
    may still be moving (press the controller's button); a stop says the same, never
    'halted'; clear_fault() refuses until the controller answers again."""
    timeout_s = 0.5
    with GcsEmulator(hexapod=sim, time_scale=2.5) as emu:  # 20 mm: 5 s of travel
        pi = PiHexapod(host="127.0.0.1", port=emu.port, timeout_s=timeout_s)
        pi.connect()
        thread, errors, _ = _move_in_thread(pi.move_absolute, [20.0, 0, 0, 0, 0, 0])
        _wait_until(lambda: emu.moving)
        t_lost = time.monotonic()
        emu.freeze()
        thread.join(timeout=10.0)
        assert not thread.is_alive(), "the move hung"
        # The read timeout, a reconnect and the confirmation's own second at most.
        assert time.monotonic() - t_lost < timeout_s + 3.0
        words = str(errors[0])
        assert isinstance(errors[0], PiFaultError) and "lost the connection" in words
        assert "may still be moving" in words and "own stop button" in words, words
        assert emu.moving  # nothing halted it: the driver does not claim otherwise
        report = pi.stop()
        assert not report.confirmed and "stop button" in report.detail, report
        with pytest.raises(HexapodFaultError):
            pi.clear_fault()
        assert pi.fault is not None and pi.fault.startswith("lost the connection")
        emu.freeze(False)
        _wait_until(lambda: not emu.moving, timeout_s=8.0)  # it finished its move meanwhile
        pi.clear_fault()  # reconnects (#24 first), no motion: cleared
        assert pi.connected and pi.fault is None
        assert pi.q()[0] == pytest.approx(sim.q()[0], abs=1e-3) == pytest.approx(20.0, abs=1e-3)
        pi.close()


def test_a_stop_on_an_unreachable_controller_is_unconfirmed(sim: SimulatedHexapod) -> None:
    """The link is down and nothing answers a reconnect: the stop says it could not reach
    the controller (never 'halted'), and the lost link is kept as the fault."""
    emu = GcsEmulator(hexapod=sim, time_scale=FAST)
    pi = PiHexapod(host="127.0.0.1", port=emu.start(), timeout_s=0.5)
    pi.connect()
    emu.stop()  # the controller is gone (its port closed)
    report = pi.stop()
    assert not report.confirmed
    assert "could not reach" in report.detail and "own stop button" in report.detail
    assert not pi.connected
    assert pi.fault is not None and "could not reach" in pi.fault
    with pytest.raises(HexapodFaultError):
        pi.clear_fault()


@pytest.fixture
def slow_pi(sim: SimulatedHexapod) -> Iterator[tuple[PiHexapod, GcsEmulator]]:
    """A controller at a quarter of the real pace (20 mm: 0.5 s of travel): the 2 mm a
    halt "at once" may travel is 50 ms of the stop's round trip, not the 4 ms ``FAST``
    leaves (a loaded CI machine's thread switch took longer: 2.07 mm)."""
    with GcsEmulator(hexapod=sim, time_scale=0.25) as emu:
        pi = PiHexapod(host="127.0.0.1", port=emu.port, timeout_s=1.0)
        pi.connect()
        yield pi, emu
        pi.close()


def test_a_stop_between_the_check_and_the_move_command_halts_it(
    slow_pi: tuple[PiHexapod, GcsEmulator], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stop that arrives after a move passed its fault check but before its MOV went out:
    the check and the command are one step, so the stop waits for the MOV and halts it.
    Before: the stop's #24 went first (nothing moving) and the MOV then ran to its target."""
    pi, emulator = slow_pi
    pi.move_absolute(np.zeros(6))
    real_call = pi._call
    reports: list[object] = []

    def call(fn, *, doing: str):  # type: ignore[no-untyped-def]
        if doing.startswith("the move"):
            stopper = threading.Thread(target=lambda: reports.append(pi.stop()))
            stopper.start()
            time.sleep(0.05)  # the stop arrives now, between the check and the MOV
        return real_call(fn, doing=doing)

    monkeypatch.setattr(pi, "_call", call)
    with pytest.raises(PiFaultError, match="stopped by operator"):
        pi.move_absolute([20.0, 0, 0, 0, 0, 0])  # 20 mm: 0.5 s at this emulator's pace
    _wait_until(lambda: bool(reports))
    monkeypatch.undo()
    assert reports[0].confirmed  # type: ignore[attr-defined]
    time.sleep(0.1)
    assert not emulator.moving
    assert pi.q()[0] < 2.0  # halted at once, not at the 20 mm target
    received = list(emulator.received)
    last_stop = len(received) - 1 - received[::-1].index("#24")
    assert last_stop > max(i for i, c in enumerate(received) if c.startswith("MOV"))


# --- the closed loop through the emulator ----------------------------------------------------


def _repositioning(*, via_emulator: bool) -> tuple[str, int, np.ndarray]:
    """Quarter preset, the fly, reference then the near pose (as the API tests): the loop with
    the rig's hexapod either directly or behind PiHexapod -> GcsEmulator over TCP."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=6000)
    emulator: GcsEmulator | None = None
    hexapod: Hexapod = rig.hexapod
    if via_emulator:
        emulator = GcsEmulator(hexapod=rig.hexapod, time_scale=0.01)
        pi = PiHexapod(host="127.0.0.1", port=emulator.start(), clock=rig.clock)
        pi.connect()
        hexapod = pi
    try:
        rig.place_sample_at_pose(REFERENCE_POSE)
        T_ref_true = rig.true_T_oct_sample()
        hint = platform_plane_hint(rig.calibration, hexapod.T_base_platform())
        reference = build_reference(
            rig.scanner.acquire(),
            method="pca+icp",
            params=SegmentationParams(),
            platform_plane_hint=hint,
        )
        rig.place_sample_at_pose(NEAR_POSE)
        loop = ServoLoop(
            scanner=rig.scanner,
            hexapod=hexapod,
            T_oct_base_estimate=rig.calibration,
            reference=reference,
            params=ServoParams(acquire_followup=False),
        )
        result = loop.run()
        return result.state, result.iterations, pose_error(T_ref_true, rig.true_T_oct_sample())
    finally:
        if emulator is not None:
            hexapod.close()  # type: ignore[attr-defined]
            emulator.stop()


def test_closed_loop_through_the_emulator_converges_like_the_simulator() -> None:
    state_sim, n_sim, err_sim = _repositioning(via_emulator=False)
    t0 = time.monotonic()
    state_pi, n_pi, err_pi = _repositioning(via_emulator=True)
    print(f"via emulator: {n_pi} iterations in {time.monotonic() - t0:.2f} s wall")
    assert state_sim == state_pi == "converged"
    print(f"true error sim {err_sim}, via emulator {err_pi}")
    # Same rig, same seeds, same pose math: the same run, to the controller's resolution.
    assert abs(n_pi - n_sim) <= 2
    np.testing.assert_allclose(err_pi[:3], err_sim[:3], atol=0.002)  # mm
    np.testing.assert_allclose(err_pi[3:], err_sim[3:], atol=0.01)  # deg
    assert np.linalg.norm(err_pi[:3]) < 0.02 and np.linalg.norm(err_pi[3:]) < 0.2


def test_a_job_whose_link_is_lost_fails_in_words_and_the_lost_link_stays_named() -> None:
    """The closed loop through the emulator, the cable pulled after two iterations: the
    job ends ``failed`` saying the hexapod lost its link and was halted (before: an
    uncaught PiFaultError, "internal error", and the runner's stop then overwrote the fault
    with "stopped by operator", hiding the lost link from /readyz)."""
    rig = SimulatedRig(preset="quarter", sample="fly", seed=6000)
    emulator = GcsEmulator(hexapod=rig.hexapod, time_scale=0.01)
    pi = PiHexapod(host="127.0.0.1", port=emulator.start(), clock=rig.clock, timeout_s=1.0)
    pi.connect()
    try:
        rig.place_sample_at_pose(REFERENCE_POSE)
        hint = platform_plane_hint(rig.calibration, pi.T_base_platform())
        reference = build_reference(
            rig.scanner.acquire(),
            method="pca+icp",
            params=SegmentationParams(),
            platform_plane_hint=hint,
        )
        rig.place_sample_at_pose(NEAR_POSE)
        loop = ServoLoop(
            scanner=rig.scanner,
            hexapod=pi,
            T_oct_base_estimate=rig.calibration,
            reference=reference,
            params=ServoParams(acquire_followup=False, max_iterations=200, k_diverging=100),
        )
        loop.subscribe(lambda r: emulator.drop_connections() if r.iteration == 1 else None)
        result = loop.run()
        assert result.state == "failed", result.reason
        assert result.reason.startswith("hexapod: lost the connection"), result.reason
        assert "reconnected and halted it" in result.reason
        pi.stop()  # what the runner does after a failed job's end: the lost link stays first
        assert pi.fault is not None and pi.fault.startswith("lost the connection")
    finally:
        pi.close()
        emulator.stop()
