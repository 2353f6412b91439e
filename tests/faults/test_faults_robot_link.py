"""Fault injection, issue 22 point 1: the robot's state told truthfully on a lost controller
link, against a real ``octservo serve`` driving PI's own client (``pipython``) through a cable
(``cable.Cable``, a loopback proxy the test cuts) to the bundled GCS emulator.

Before: jog away from home, ``POST /robot/home``, cut the connection 30 ms later: home answered
503 "the hexapod did not move" although it was moving; ``POST /robot/stop`` answered **200 "the
robot is halted"** with no stop sent (the driver had no connection); ``GET /devices`` answered
500 until a reconnect, and the robot reached home 1.5 s later. A real C-887 finishes a commanded
move when its host goes away, as the emulator does.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import tomli_w
from kits.api_testkit import assert_problem
from kits.cable import Cable
from kits.faults_kit import wait_for
from kits.served import Served, served

from server.devices.pi.emulator import GcsEmulator
from server.devices.sim.hexapod import SimulatedHexapod

pytestmark = pytest.mark.faults

#: The emulator's pace: a 3 mm move home takes ~0.3 s of travel and 0.15 s of settling.
TIME_SCALE = 1.0
JOGS = 3  # 1 mm each, away from home


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[Served, GcsEmulator, Cable]]:
    """A server whose hexapod is PI's client at a cable's end, the emulator beyond it."""
    model = SimulatedHexapod(seed=9)
    # A real hexapod's rig: its scanner replays a recorded volume (a simulated scanner only
    # sees the simulator's hexapod), its calibration is in the file as a real one must be.
    recorded = tmp_path / "recorded"
    recorded.mkdir()
    np.save(recorded / "a.npy", np.zeros((8, 8, 16), np.uint8))
    (recorded / "a.json").write_text('{"voxel_size_um": [20.0, 20.0, 3.46]}')
    with (
        GcsEmulator(hexapod=model, time_scale=TIME_SCALE, referenced=True) as emulator,
        Cable(emulator.port) as cable,
    ):
        rig_file = tmp_path / "link.toml"
        rig_file.write_text(
            tomli_w.dumps(
                {
                    "rig": {"id": "link-1"},
                    "scanner": {"driver": "replay", "replay": {"folder": "recorded", "loop": True}},
                    "hexapod": {
                        "driver": "pi",
                        "pi": {"host": "127.0.0.1", "port": cable.port, "timeout_s": 1.0},
                    },
                    "calibration": {"T_oct_base": np.eye(4).tolist()},
                }
            )
        )
        with served(tmp_path / "data", rig_file=rig_file) as srv:
            yield srv, emulator, cable


def _away_from_home(c: httpx.Client) -> None:
    for _ in range(JOGS):
        r = c.post("/api/v1/robot/jog", json={"translation_mm": [1.0, 0.0, 0.0]})
        assert r.status_code == 200, r.text


def _home_cut_mid_move(
    srv: Served, emulator: GcsEmulator, cut: Any
) -> tuple[httpx.Response, float]:
    """``POST /robot/home`` in a thread; ``cut()`` 30 ms into the move. Its answer, and the
    emulator's X when the cable was cut."""
    answer: list[httpx.Response] = []

    def home() -> None:
        with srv.client("operator") as c:
            answer.append(c.post("/api/v1/robot/home"))

    thread = threading.Thread(target=home)
    thread.start()
    wait_for("the emulator to move", lambda: emulator.moving, timeout_s=10.0)
    time.sleep(0.03)
    x_cut = float(emulator.hexapod.q()[0])
    cut()
    thread.join(timeout=30.0)
    assert answer, "home never answered"
    return answer[0], x_cut


def test_a_cable_cut_mid_move_is_answered_by_a_reconnect_and_a_confirmed_halt(
    rig: tuple[Served, GcsEmulator, Cable],
) -> None:
    srv, emulator, cable = rig
    with srv.client("operator") as c:
        _away_from_home(c)
        r, _ = _home_cut_mid_move(srv, emulator, cable.cut)
        problem = assert_problem(r, 503)
        assert (
            "did not complete" in problem["detail"]
            and "reconnected and halted" in problem["detail"]
        ), problem
        assert "did not move" not in problem["detail"]
        # Halted on the way (a C-887 left alone would have gone on to home).
        time.sleep(0.5)
        assert not emulator.moving
        x = float(emulator.hexapod.q()[0])
        assert 0.0 < x < JOGS
        devices = c.get("/api/v1/devices")
        assert devices.status_code == 200, devices.text
        hexapod = devices.json()["hexapod"]
        assert hexapod["connected"] and hexapod["fault"].startswith("lost the connection")
        assert hexapod["state"] == "faulted"
        assert devices.json()["robot"]["q"][0] == pytest.approx(x, abs=1e-3)
        ready = c.get("/readyz").json()
        assert ready["hexapod_fault"].startswith("lost the connection")
        # A stop now reaches the controller and is confirmed; the lost link stays named first.
        stop = c.post("/api/v1/robot/stop")
        assert stop.status_code == 200, stop.text
        assert stop.json()["halt_confirmed"] is True
        assert stop.json()["fault"].startswith("lost the connection")
        assert c.post("/api/v1/robot/clear-fault").json()["fault"] is None
        assert c.post("/api/v1/robot/home").status_code == 200
        assert float(emulator.hexapod.q()[0]) == pytest.approx(0.0, abs=1e-3)


def test_a_link_that_stays_down_is_never_called_halted(
    rig: tuple[Served, GcsEmulator, Cable],
) -> None:
    srv, emulator, cable = rig
    with srv.client("operator") as c:
        _away_from_home(c)
        r, _ = _home_cut_mid_move(srv, emulator, cable.unplug)
        problem = assert_problem(r, 503)
        assert "may still be moving" in problem["detail"], problem
        assert "own stop button" in problem["detail"]
        # Nothing could halt it: the controller finishes its move, as a real one does.
        wait_for("the move to end", lambda: not emulator.moving, timeout_s=10.0)
        assert float(emulator.hexapod.q()[0]) == pytest.approx(0.0, abs=1e-3)
        devices = c.get("/api/v1/devices")
        assert devices.status_code == 200, devices.text
        hexapod = devices.json()["hexapod"]
        assert not hexapod["connected"] and devices.json()["robot"] is None
        assert hexapod["state"] == "faulted"
        assert "could not reach" in hexapod["fault"]
        ready = c.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["checks"]["rig"] == "not connected: hexapod"
        assert "could not reach" in ready.json()["hexapod_fault"]
        # The e-stop says it is NOT confirmed, with what to do, and still answers quickly.
        t0 = time.monotonic()
        stop = assert_problem(c.post("/api/v1/robot/stop"), 503)
        assert time.monotonic() - t0 < 5.0
        assert stop["type"].endswith("halt-unconfirmed") and stop["halt_confirmed"] is False
        assert "NOT confirmed" in stop["detail"] and "own stop button" in stop["detail"]
        kept = assert_problem(c.post("/api/v1/robot/clear-fault"), 503)
        assert "not cleared" in kept["detail"]
        assert c.get("/api/v1/devices").json()["hexapod"]["fault"] is not None
        # The cable back: clearing reconnects (#24 first, motion read), then it may move.
        cable.plug()
        cleared = c.post("/api/v1/robot/clear-fault")
        assert cleared.status_code == 200, cleared.text
        assert cleared.json()["fault"] is None
        assert c.get("/api/v1/devices").json()["hexapod"]["connected"]
        assert c.get("/api/v1/devices").json()["hexapod"]["state"] == "ready"
        audit = srv.client("admin").get("/api/v1/audit?limit=50").json()["items"]
        stops = [e for e in audit if e["action"] == "robot.stop"]
        assert stops and stops[0]["detail"]["halt_confirmed"] is False


def test_the_console_says_a_lost_link_and_never_halted(
    rig: tuple[Served, GcsEmulator, Cable],
) -> None:
    """The console in Chromium with the cable unplugged: the banner names the lost link and
    the hexapod not connected (the devices poll has no pose to show: no script error), and the
    e-stop says the halt is NOT confirmed, in a notice that stays until dismissed."""
    from kits.console_testkit import chromium

    srv, _emulator, cable = rig
    with chromium() as browser:
        page = browser.page
        page.goto(f"{srv.url}/?token={srv.tokens['operator']}")
        page.get_by_text("operator-faults (operator)").wait_for()
        cable.unplug()
        banner = page.locator(".banner-line.fault", has_text="HEXAPOD NOT CONNECTED")
        banner.wait_for(timeout=20_000)
        fault = page.locator(".banner-line.fault", has_text="HEXAPOD FAULT")
        assert "could not reach" in fault.inner_text()
        page.locator("#estop").click()
        notice = page.get_by_text("THE HALT IS NOT CONFIRMED")
        notice.wait_for(timeout=10_000)
        assert "own stop button" in notice.inner_text()
        page.wait_for_timeout(9_000)  # longer than an ordinary notice stays
        assert notice.is_visible()
        assert not [e for e in browser.errors_but_the_3d_view_off() if "503" not in e], (
            browser.errors
        )
