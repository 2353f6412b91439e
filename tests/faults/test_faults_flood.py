"""Fault injection, issue 22 point 2: an e-stop no connection flood can starve, against a real
``octservo serve``, the flood from another process (``flood_kit``).

Before: with 1000 connections held open by a client without a token (idle ones, half-sent
header blocks, half-sent bodies), the e-stop answered 503 "Service Unavailable" in plain text
(uvicorn's ``limit_concurrency=1000``) and the job kept moving the robot; the held connections
were still open after 65 s. Now (``server/api/connections.py``, ``server/api/inflight.py``):
a request head has a deadline, an address and the server in all hold a bounded number of
connections (the oldest idle one is closed for a new one) and of requests in flight (503 past
it), and the stops' lane is neither counted nor refused: the stop answers at once, the job
ends ``stopped`` and the flood's connections are closed within the bounds. The console's
stop buttons work in real Chromium while its own address floods the server. Issue 27: the
first press, sent as the burst arrives, no longer waits for the event loop to take in the
burst (``server/api/stop_door.py`` accepts the port and answers the stop apart).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.faults_kit import wait_for
from kits.flood_kit import KINDS, FloodKind, fd_room, flood
from kits.served import Served, served

from server.api.connections import DEFAULT_LIMITS, HEAD_TIMEOUT_S
from server.api.middleware import BODY_STALL_TIMEOUT_S

pytestmark = pytest.mark.faults

FLOOD = 1000
#: The attacker of the API tests: another address of this host than the test's (127.0.0.1).
ATTACKER = "127.0.0.2"
#: Where the browser tests check the job from while the console's own address floods.
BYSTANDER = "127.0.0.3"
#: The issue's bound, on the median of ``ESTOP_REPEATS`` presses (as test_faults_stop). The
#: first press is sent with the flood's last bytes, while the server still takes in its burst
#: of 1000 connections beside the job: within ``FIRST_BOUND_S`` (issue 27: it waited for the
#: event loop to accept and answer the burst, 0.45-1.2 s on the 2-core machine; the stop door
#: answers it apart, p99 in docs/results.md: this bound leaves a loaded CI machine room); a
#: browser's one press, the flood held, within ``BROWSER_BOUND_S``.
ESTOP_BOUND_S = 0.2
FIRST_BOUND_S = 0.25
BROWSER_BOUND_S = 1.0
ESTOP_REPEATS = 5
#: The browser tests click once the server has taken in the flood (held, not arriving).
SETTLE_S = 1.0
#: Beyond a bound, how late a held connection may be closed (a loaded 2-core machine).
CLOSE_SLACK_S = 5.0
#: What the flood's connections may get back, by kind: nothing (closed as the oldest idle
#: connection over its address's cap, or idle past the head deadline), a 408 (part of a head
#: past its deadline, a body stalled), a 503 (past its address's requests in flight).
ANSWERS: dict[FloodKind, set[str]] = {
    "idle": {"none"},
    "head": {"none", "408"},
    "body": {"none", "408", "503"},
}


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served(tmp_path_factory.mktemp("faults-flood") / "data") as s:
        yield s


@pytest.fixture(scope="module")
def biopsy_id(srv: Served) -> int:
    return prepare_reference(srv)["biopsy"]


def _client(srv: Served, role: str, *, address: str = "") -> httpx.Client:
    """``srv.client(role)``, from ``address`` (another peer than 127.0.0.1) if given."""
    transport = httpx.HTTPTransport(local_address=address) if address else None
    return srv.client(role, transport=transport)


@pytest.fixture
def room() -> None:
    """Skip (before any job starts) where the flood cannot hold its sockets."""
    why = fd_room(FLOOD)
    if why is not None:
        pytest.skip(why)


def _running_job(srv: Served, biopsy_id: int) -> dict[str, Any]:
    """A slow job (0.5 % of the rotation error per iteration), running, on a hexapod without
    a fault and a rig without another job (an earlier test's e-stop, or its failure)."""
    with srv.client("operator") as c:
        if c.get("/api/v1/jobs", params={"state": "running"}).json()["items"]:
            assert c.post("/api/v1/robot/stop").status_code == 200
            wait_for(
                "the earlier job to end",
                lambda: not c.get("/api/v1/jobs", params={"state": "running"}).json()["items"],
            )
        assert c.post("/api/v1/robot/clear-fault").status_code == 200
        place = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
        body = {
            "strategy": "paper",
            "control_step_s": 0.01,
            "max_iterations": 1000,
            "k_diverging": 100,
        }
        r = c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        return wait_for(  # type: ignore[no-any-return]
            f"job {job_id} to reach iteration 3",
            lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["iteration"] >= 3 and j,
        )


def _presses(srv: Served, n: int) -> list[tuple[float, httpx.Response]]:
    """``n`` e-stops, one after the other, each on a connection of its own (as a console
    opens one when its idle ones were closed): latency and answer."""
    clients = [srv.client("operator") for _ in range(n)]  # made before: not timed
    out = []
    try:
        for c in clients:
            t0 = time.perf_counter()
            r = c.post("/api/v1/robot/stop")
            out.append((time.perf_counter() - t0, r))
    finally:
        for c in clients:
            c.close()
    return out


def _ended(srv: Served, job_id: int, *, address: str = "") -> dict[str, Any]:
    with _client(srv, "viewer", address=address) as c:
        return wait_for(  # type: ignore[no-any-return]
            f"job {job_id} to end",
            lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["state"] != "running" and j,
            timeout_s=15.0,
        )


@pytest.mark.parametrize("kind", KINDS)
def test_the_estop_answers_at_once_under_1000_held_connections(
    srv: Served, biopsy_id: int, kind: FloodKind, tmp_path: Path, room: None
) -> None:
    job = _running_job(srv, biopsy_id)
    out = tmp_path / "flood.json"
    # The body kind POSTs to the e-stop's own path: a stop with a body is not in the lane.
    stop_path = "/api/v1/robot/stop"
    with flood(srv.url, kind=kind, n=FLOOD, out=out, source=ATTACKER, path=stop_path) as f:
        assert f.opened == FLOOD
        presses = _presses(srv, ESTOP_REPEATS)
        latencies = [t for t, _ in presses]
        shown = ", ".join(f"{t * 1e3:.0f}" for t in latencies)
        print(f"{kind}: e-stops under {FLOOD} held connections: {shown} ms")
        first = presses[0][1]
        assert first.status_code == 200, first.text
        assert first.headers["content-type"] == "application/json"
        assert first.json()["stopped_job_id"] == job["id"]
        assert [r.status_code for _, r in presses] == [200] * ESTOP_REPEATS
        assert statistics.median(latencies) < ESTOP_BOUND_S, latencies
        assert max(latencies) < FIRST_BOUND_S, latencies
        ended = _ended(srv, job["id"])
        assert ended["state"] == "stopped", ended
        assert "emergency" in ended["reason"]
        with srv.client("viewer") as c:  # another address than the flood's: served as ever
            assert c.get("/api/v1/devices").status_code == 200
        if kind == "body":  # the flooding address itself: its stop goes through, not the rest
            with _client(srv, "operator", address=ATTACKER) as c:
                assert c.post("/api/v1/robot/stop").status_code == 200
                busy = c.get("/api/v1/devices")
            assert busy.status_code == 503, busy.text
            assert busy.headers["content-type"] == "application/problem+json"
            assert busy.headers["retry-after"] == "5"
            assert f"{ATTACKER} has {DEFAULT_LIMITS.per_peer_in_flight} requests" in busy.text
        bound_s = HEAD_TIMEOUT_S if kind != "body" else BODY_STALL_TIMEOUT_S
        held = f.result(timeout_s=bound_s + CLOSE_SLACK_S + 30)
    closed = held["closed_after_s"]
    print(
        f"{kind}: the flood's answers {held['statuses']}, closed after "
        f"{min(closed):.2f}-{max(closed):.2f} s, {held['open_after_2s']} open 2 s after it was "
        "all sent"
    )

    # Every held connection closed, within its bound; at most an address's share meanwhile.
    assert held["still_open"] == 0, held
    assert max(held["closed_after_s"]) < bound_s + CLOSE_SLACK_S, held
    cap = DEFAULT_LIMITS.per_peer if kind != "body" else DEFAULT_LIMITS.per_peer_in_flight
    assert held["open_after_2s"] <= cap, held
    assert set(held["statuses"]) <= ANSWERS[kind], held["statuses"]
    if kind == "body":  # past the address's requests in flight: a problem, at once
        assert held["statuses"].get("408", 0) <= cap and "503" in held["statuses"]
        assert "retry-after: 5\r\n" in held["sample_503"].lower()
        assert "application/problem+json" in held["sample_503"]
    assert srv.alive()


# -- the console in real Chromium, its own address flooding the server ---------------------


def _console_on_job(browser: Any, srv: Served, job_id: int) -> Any:
    page = browser.page
    page.goto(f"{srv.url}/?token={srv.tokens['operator']}")
    page.get_by_text("operator-faults (operator)").wait_for()
    page.goto(f"{srv.url}/#/jobs/{job_id}")
    page.wait_for_selector(f"section.job[data-job-id='{job_id}'][data-state=running]")
    return page


def test_the_consoles_emergency_stop_works_under_a_flood_from_its_own_address(
    srv: Served, biopsy_id: int, tmp_path: Path, room: None
) -> None:
    """The worst case for the per-address caps: the flood (1000 idle connections) comes from
    the console's own address; its oldest idle connections, the console's, are closed first."""
    from kits.console_testkit import chromium

    with chromium() as browser:  # first: it may skip (no browser here)
        job = _running_job(srv, biopsy_id)
        page = _console_on_job(browser, srv, job["id"])
        out = tmp_path / "flood.json"
        with flood(srv.url, kind="idle", n=FLOOD, out=out, hold_s=5.0) as f:
            assert f.opened == FLOOD
            time.sleep(SETTLE_S)
            with page.expect_response(lambda r: r.url.endswith("/api/v1/robot/stop")) as answer:
                t0 = time.perf_counter()
                page.locator("#estop").click()
            took_s = time.perf_counter() - t0
            assert answer.value.status == 200
            # The browser's own measure of the request: from its start to the response's end.
            answer.value.finished()
            fetch_s = answer.value.request.timing["responseEnd"] / 1e3
            ended = _ended(srv, job["id"], address=BYSTANDER)
            toast = page.get_by_text(
                "Emergency stop: the robot is halted (its controller confirmed it) and job "
                f"{job['id']}"
            )
            toast.wait_for(timeout=5_000)
    print(
        f"the console's e-stop under the flood: its request {fetch_s * 1e3:.0f} ms, "
        f"{took_s * 1e3:.0f} ms from the click"
    )
    assert fetch_s < BROWSER_BOUND_S
    assert ended["state"] == "stopped" and "emergency" in ended["reason"], ended


def test_the_consoles_job_stop_works_under_a_flood_from_its_own_address(
    srv: Served, biopsy_id: int, tmp_path: Path, room: None
) -> None:
    """``Stop this job`` (``POST /jobs/{id}/stop``, the other route of the lane) while the
    console's address holds 1000 half-sent header blocks."""
    from kits.console_testkit import chromium

    with chromium() as browser:  # first: it may skip (no browser here)
        job = _running_job(srv, biopsy_id)
        page = _console_on_job(browser, srv, job["id"])
        with flood(srv.url, kind="head", n=FLOOD, out=tmp_path / "flood.json", hold_s=5.0):
            time.sleep(SETTLE_S)
            t0 = time.perf_counter()
            page.get_by_role("button", name="Stop this job").click()
            page.wait_for_selector("section.job[data-state=stopped]", timeout=10_000)
            took_s = time.perf_counter() - t0
            said = page.locator("section.job .state").inner_text()
        ended = _ended(srv, job["id"], address=BYSTANDER)
    print(f"the console's job stop under the flood: {took_s * 1e3:.0f} ms from the click")
    assert "stopped by operator-faults" in said, said
    assert ended["state"] == "stopped" and "stopped by operator-faults" in ended["reason"]
    assert took_s < 5.0  # it answers once the loop's current step has ended
