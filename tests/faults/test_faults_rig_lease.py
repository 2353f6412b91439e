"""Fault injection, issue 22 point 4: one server per rig, against real ``octservo serve``
processes on one data dir (SQLite) and on one shared PostgreSQL.

Before: a second ``octservo serve --rig-id rig-1`` on a shared PostgreSQL, started while the
first served rig-1 and ran a job, started; it marked the first's job ``interrupted`` while its
robot was still moving (the first then reported it so too), and accepted a repositioning on
rig-1 itself, answering 500 "a stored file is missing" (the reference's files live in the
first server's data dir). Now the second refuses to start in one sentence naming the holder;
only the holder ends its rig's jobs; a biopsy whose files are elsewhere says where (409).
"""

from __future__ import annotations

import signal
import socket
from pathlib import Path

import pytest
from kits.api_testkit import assert_problem, prepare_reference
from kits.faults_kit import start_job, wait_for, wait_iterations
from kits.served import Served, cli, free_port, served

pytestmark = pytest.mark.faults


def _second_serve(data_dir: Path, *args: str) -> str:
    """``octservo serve`` that must refuse: its exit status 2 and its one sentence."""
    r = cli(
        "serve", "--data-dir", str(data_dir), "--port", str(free_port()), "--no-viser",
        "--preset", "quarter", "--realism", "ideal", *args,
        timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    return r.stderr.strip()


def _job_state(srv: Served, job_id: int) -> str:
    with srv.client("viewer") as c:
        return str(c.get(f"/api/v1/jobs/{job_id}").json()["state"])


def test_a_second_server_on_one_data_dir_refuses_and_leaves_the_job_alone(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    with served(data) as first:
        job = start_job(first, prepare_reference(first)["biopsy"])
        wait_iterations(first, job["id"], 2)
        said = _second_serve(data)
        assert said.startswith("octservo serve: rig 'sim' is already served by octservo on")
        assert f"{socket.gethostname()}:{first.url.rsplit(':', 1)[1]}" in said, said
        assert f"pid {first.process.pid}" in said and "since" in said
        assert "--rig-id" in said  # what to do
        assert said.count("\n") == 0
        assert _job_state(first, job["id"]) == "running"  # not marked interrupted under it
        wait_iterations(first, job["id"], 4)  # and it goes on
        # The holder dies: the lock goes with it, and the next server takes the rig and
        # ends the job the dead one left (only the holder may).
        first.process.send_signal(signal.SIGKILL)
        first.process.wait(10)
    with served(data) as second:
        assert _job_state(second, job["id"]) == "interrupted"


def test_two_servers_for_one_rig_on_a_shared_postgresql(tmp_path: Path, pg_url: str) -> None:
    db = ["--database-url", pg_url]
    with served(tmp_path / "a", database_url=pg_url, extra_args=[*db, "--rig-id", "rig-1"]) as a:
        ids = prepare_reference(a)
        job = start_job(a, ids["biopsy"])
        wait_iterations(a, job["id"], 2)
        said = _second_serve(tmp_path / "b", *db, "--rig-id", "rig-1")
        assert "rig 'rig-1' is already served by octservo on" in said, said
        assert str(tmp_path / "a") in said  # where its biopsies' files are
        assert _job_state(a, job["id"]) == "running"
        # Another rig on the same database starts; a rig-1 biopsy's files are not in its data
        # dir: it says where they are (409), never a 500.
        with served(
            tmp_path / "b", database_url=pg_url, extra_args=[*db, "--rig-id", "rig-2"]
        ) as b:
            assert _job_state(b, job["id"]) == "running"  # rig-2 does not end rig-1's jobs
            with b.client("operator") as c:
                for r in (
                    c.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json={}),
                    c.get(f"/api/v1/biopsies/{ids['biopsy']}/volume"),
                ):
                    problem = assert_problem(r, 409)
                    assert problem["type"].endswith("files-elsewhere"), problem
                    assert "rig 'rig-1'" in problem["detail"]
                    assert f"pid {a.process.pid}" in problem["detail"]
                    assert "--store-url" in problem["detail"]
        assert _job_state(a, job["id"]) == "running"
        with a.client("lims") as c:
            assert c.post(f"/api/v1/jobs/{job['id']}/stop").json()["state"] == "stopped"
    # Released on exit: the rig may be served again at once, from the other data dir.
    with served(tmp_path / "b", database_url=pg_url, extra_args=[*db, "--rig-id", "rig-1"]) as b:
        wait_for("the server", lambda: b.alive())
