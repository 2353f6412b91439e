"""Fault injection, issue 22 point 3: no motion without a record, against a real ``octservo
serve`` on a PostgreSQL of the test's own that is killed mid-job.

Before: with PostgreSQL killed, ``clear-fault`` answered 500 and cleared the fault, a 0.5 mm
``jog`` answered 500 and moved 0.5 mm, ``home`` answered 500 and homed (the audit was written
after the motion). Now every robot command is written to the audit as intended before it acts:
with the database down each is refused in words (503) and nothing moves; the e-stop still
works, is kept on disk (the stop journal) and written to the audit once the database is back,
or by the next start when the server is killed before.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa
from conftest import missing_or_skip, postgres_unavailable
from kits.api_testkit import assert_problem, prepare_reference
from kits.faults_kit import start_job, wait_for, wait_iterations
from kits.pg_server import PgServer, find_bin_dir, pg_server
from kits.served import served

from server.store import open_database
from server.store.models import AuditEvent
from server.store.pending import kept_audits

pytestmark = pytest.mark.faults


@pytest.fixture
def own_pg() -> Iterator[PgServer]:
    """A PostgreSQL server of this test's own: it is killed."""
    why = postgres_unavailable()
    if why is not None:
        missing_or_skip("postgres", why)
    bin_dir = find_bin_dir()
    assert bin_dir is not None
    with pg_server(bin_dir) as server:
        yield server


def test_with_the_database_killed_no_robot_command_acts_unrecorded(
    tmp_path: Path, own_pg: PgServer
) -> None:
    url = own_pg.new_database()
    data = tmp_path / "data"
    with served(data, database_url=url, extra_args=["--database-url", url]) as srv:
        biopsy_id = prepare_reference(srv)["biopsy"]
        job = start_job(srv, biopsy_id)
        wait_iterations(srv, job["id"], 2)
        own_pg.kill()
        with srv.client("operator") as c:
            # The job cannot record its trace: the robot is stopped and it fails, in words.
            ended = wait_for(
                "the job to end",
                lambda: (
                    (j := c.get(f"/api/v1/jobs/{job['id']}").json())["state"] != "running" and j
                ),
                timeout_s=30.0,
            )
            assert ended["state"] == "failed" and "could not be stored" in ended["reason"]
            wait_for(  # its end waits a moment for the store before it lets the rig go
                "the rig to be free",
                lambda: c.get("/api/v1/devices").json()["busy"] is None,
                timeout_s=30.0,
            )
            q0 = c.get("/api/v1/devices").json()["robot"]["q"]
            for path, body in (
                ("/api/v1/robot/jog", {"translation_mm": [0.5, 0.0, 0.0]}),
                ("/api/v1/robot/home", None),
            ):
                problem = assert_problem(c.post(path, json=body), 503)
                assert problem["type"].endswith("audit-unavailable"), problem
                assert "nothing moved" in problem["detail"]
                assert c.get("/api/v1/devices").json()["robot"]["q"] == q0, path
            assert_problem(c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json={}), 503)
            assert c.get("/api/v1/devices").json()["robot"]["q"] == q0
            # The e-stop works, and is kept locally until the database takes it.
            stop = c.post("/api/v1/robot/stop")
            assert stop.status_code == 200, stop.text
            assert stop.json()["halt_confirmed"] is True
            assert kept_audits(data) == 1
            # Clearing the fault is a robot command too: refused, and the fault stays.
            problem = assert_problem(c.post("/api/v1/robot/clear-fault"), 503)
            assert problem["type"].endswith("audit-unavailable")
            assert c.get("/api/v1/devices").json()["hexapod"]["fault"] is not None
        own_pg.start()
        wait_for(
            "the e-stop's audit to reach the database",
            lambda: kept_audits(data) == 0,
            timeout_s=30.0,
        )
        with srv.client("admin") as c:
            events = c.get("/api/v1/audit?limit=200").json()["items"]
        actions = [e["action"] for e in events]
        assert actions.count("robot.stop") == 1
        # Nothing refused was recorded as done (nor as intended: it never got that far).
        assert not {"robot.jog", "robot.home", "robot.jog.intended", "robot.home.intended"} & set(
            actions
        )


def test_an_e_stop_answered_then_the_server_killed_is_audited_by_the_next_start(
    tmp_path: Path, own_pg: PgServer
) -> None:
    """The answer comes once the stop's entry is on disk (the stop journal): the database
    down (the writer cannot take it) and the server SIGKILLed right after the answer, the
    next start writes it to the audit."""
    url = own_pg.new_database()
    data = tmp_path / "data"
    with served(data, database_url=url, extra_args=["--database-url", url]) as srv:
        with srv.client("operator") as c:
            assert c.get("/api/v1/devices").status_code == 200  # its token cached
            own_pg.kill()
            stop = c.post("/api/v1/robot/stop")
            assert stop.status_code == 200, stop.text
            assert stop.json()["halt_confirmed"] is True
        srv.process.send_signal(signal.SIGKILL)
        srv.process.wait(10)
    assert kept_audits(data) == 1
    own_pg.start()
    with served(data, database_url=url, extra_args=["--database-url", url], issue_tokens=False):
        assert kept_audits(data) == 0
    with open_database(data, url) as db, db.session() as s:
        stops = s.scalars(sa.select(AuditEvent).where(AuditEvent.action == "robot.stop")).all()
        assert [e.detail["halt_confirmed"] for e in stops] == [True]
