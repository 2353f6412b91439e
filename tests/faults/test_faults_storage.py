"""Fault injection, issue 8 items 4 and 8: storage faults against a real `octservo serve` on a
small filesystem of its own (a tmpfs that really fills up, then turns read-only).

Before: a job on a full disk stayed ``running`` with the rig free and its event stream never
ended; every disk-full error was a bare 500; ``DELETE /biopsies/{id}`` answered 500 while full
(so space could not be freed through the API) and, on a read-only store, removed the row and
left the files; a job's reason showed a server path; 8 SIGKILLs left 414 MB of unreferenced
folders that nothing cleaned; a read-only data dir gave a traceback at startup.
"""

from __future__ import annotations

import errno
import json
import os
import sqlite3
from pathlib import Path

import httpx
import pytest
import sqlalchemy.exc as sa_exc
from kits.api_testkit import (
    NEAR_POSE,
    assert_problem,
    follow_events,
    issue_tokens,
    make_settings,
    parse_sse,
    place,
    prepare_reference,
    register_and_acquire,
    running_app,
)
from kits.faults_kit import (
    fill,
    read_only,
    remount,
    small_disk,
    start_job,
    wait_for,
)
from kits.served import cli, served

from server.api.routers import patients as patients_router
from server.services import job_records
from server.store import open_database
from server.store import repository as repo
from server.store import repository as repo_module
from server.store.faults import storage_fault
from server.store.models import JobState

pytestmark = pytest.mark.faults


def _events(srv: object, job_id: int) -> list[dict]:
    with (
        httpx.Client(base_url=srv.url, headers=srv.headers("viewer"), timeout=60.0) as c,  # type: ignore[attr-defined]
        c.stream("GET", f"/api/v1/jobs/{job_id}/events") as r,
    ):
        assert r.status_code == 200
        return list(parse_sse(r.iter_lines()))


def _stored_state(data_dir: Path, job_id: int) -> str:
    with open_database(data_dir) as db, db.session() as s:
        return str(repo.get_job(s, job_id).state)


def test_a_full_then_read_only_disk(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", size_mib=48) as disk, served(disk / "d") as srv:
        ids = prepare_reference(srv)
        folder = srv.data_dir / "biopsies"
        assert len(list(folder.iterdir())) == 1
        assert (srv.data_dir / ".octservo-reserve").stat().st_size == 8 << 20

        # A job running when the disk fills up ends `failed`, its stream closes, the rig is
        # free, and the database says so too (no ghost `running` job).
        job = start_job(srv, ids["biopsy"], slow=False)  # converges in ~30 iterations
        filler = fill(disk)
        events = _events(srv, job["id"])
        end = events[-1]["data"]
        assert events[-1]["event"] == "state"
        assert end["state"] == "failed", end
        assert "disk is full" in end["reason"]
        assert str(disk) not in end["reason"] and "/" not in end["reason"].split("DELETE")[0]
        ids_seen = [e["id"] for e in events]
        assert ids_seen == sorted(set(ids_seen))  # increasing, none twice
        with srv.client("viewer") as c:
            assert c.get(f"/api/v1/jobs/{job['id']}").json()["state"] == "failed"
            assert c.get("/api/v1/devices").json()["busy"] is None
        assert _stored_state(srv.data_dir, job["id"]) == "failed", [
            line for line in srv.log().splitlines() if "writ" in line or "reserve" in line
        ]

        # On the full disk: an acquisition and a repositioning are refused in words (507).
        with srv.client("operator") as c:
            for path in (
                f"/api/v1/samples/{ids['sample']}/biopsies",
                f"/api/v1/biopsies/{ids['biopsy']}/reposition",
            ):
                problem = assert_problem(c.post(path), 507)
                assert "MiB free" in problem["detail"] and "needs about" in problem["detail"]
                assert "delete old biopsies" in problem["detail"]

        # A second reference, stored before the disk turns read-only below.
        filler.unlink()
        with srv.client("operator") as c:
            second = c.post(f"/api/v1/samples/{ids['sample']}/biopsies")
            assert second.status_code == 201, second.text
        filler = fill(disk)

        # Delete on the full disk works (the reserve makes room for the database's write).
        with srv.client("admin") as c:
            r = c.delete(f"/api/v1/biopsies/{ids['biopsy']}")
            assert r.status_code == 204, r.text
            assert c.get(f"/api/v1/biopsies/{ids['biopsy']}").status_code == 404
        assert len(list(folder.iterdir())) == 1  # only the second one's folder is left
        filler.unlink()

        # On a read-only store, a delete changes nothing: 503, the row and the files stay; a
        # repositioning, whose follow-up could not be stored, is refused before the robot
        # moves (before: it moved the robot all the way and then failed), and /readyz says
        # which folder (no server path).
        bid = second.json()["id"]
        with read_only(folder):
            with srv.client("admin") as c:
                problem = assert_problem(c.delete(f"/api/v1/biopsies/{bid}"), 503)
                assert "read-only" in problem["detail"]
                assert c.get(f"/api/v1/biopsies/{bid}").status_code == 200
            assert len(list(folder.iterdir())) == 1
            with srv.client("operator") as c:
                ready = c.get("/readyz")
                assert ready.status_code == 503
                assert "biopsies/ folder is not writable" in ready.json()["checks"]["store"]
                assert str(srv.data_dir) not in ready.text
                q0 = c.get("/api/v1/devices").json()["robot"]["q"]
                n_jobs = c.get("/api/v1/jobs").json()["total"]
                place = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
                assert c.post("/api/v1/sim/placement", json=place).status_code == 200
                problem = assert_problem(c.post(f"/api/v1/biopsies/{bid}/reposition"), 503)
                assert "refused before anything moves" in problem["detail"], problem
                assert str(srv.data_dir) not in problem["detail"]
                assert c.get("/api/v1/devices").json()["robot"]["q"] == q0
                assert c.get("/api/v1/jobs").json()["total"] == n_jobs
                assert_problem(c.post(f"/api/v1/samples/{ids['sample']}/biopsies"), 503)
            with srv.client("viewer") as c:  # what a viewer reads names no server path
                listed = json.dumps(c.get("/api/v1/jobs").json())
                assert str(srv.data_dir) not in listed and "Errno" not in listed
        with srv.client("admin") as c:  # writable again: the delete goes through
            assert c.delete(f"/api/v1/biopsies/{bid}").status_code == 204
        assert list(folder.iterdir()) == []
        assert srv.alive()


def test_a_read_only_data_dir_is_refused_with_a_sentence(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", size_mib=4) as disk:
        (disk / "existing").mkdir()
        remount(disk, "ro")
        try:
            for data_dir in (disk / "existing", disk / "new"):
                r = cli("serve", "--data-dir", str(data_dir), "--no-viser", "--port", "1")
                assert r.returncode == 2, (r.stdout, r.stderr)
                assert "Traceback" not in r.stderr
                assert r.stderr.strip().splitlines() == [
                    f"octservo serve: the data dir {data_dir} is not writable "
                    "(Read-only file system); choose another with --data-dir or fix its "
                    "permissions"
                ]
        finally:
            remount(disk, "rw")


def test_orphans_of_killed_writes_are_swept_and_audited(tmp_path: Path) -> None:
    data_dir = tmp_path / "d"
    with open_database(data_dir):
        pass
    biopsies = data_dir / "biopsies"
    leftovers = {
        biopsies / "0123456789abcdef0123456789abcdef" / "volume.ome.zarr" / "0" / "0.0.0": 300_000,
        biopsies
        / "fedcba9876543210fedcba9876543210"
        / ".volume.ome.zarr.tmp-0123456789ab"
        / "x": 200,
        data_dir / "meshes" / ".ant.stl.tmp-abcdefabcdef": 1000,
        data_dir / ".admin-token.tmp-111111111111": 44,
    }
    for path, size in leftovers.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(os.urandom(size))
    with served(data_dir) as srv:
        assert sorted(p.name for p in biopsies.iterdir()) == []
        assert not (data_dir / "meshes" / ".ant.stl.tmp-abcdefabcdef").exists()
        assert not (data_dir / ".admin-token.tmp-111111111111").exists()
        with srv.client("admin") as c:
            (entry,) = c.get("/api/v1/audit", params={"target": "store"}).json()["items"]
        assert entry["action"] == "store.sweep"
        assert entry["detail"]["removed"] == 4
        assert entry["detail"]["bytes"] == sum(leftovers.values())
        # The sweep keeps what rows reference: a biopsy acquired now survives a restart.
        ids = prepare_reference(srv)
    with served(data_dir, issue_tokens=False) as srv:
        assert len(list(biopsies.iterdir())) == 1
    with open_database(data_dir) as db, db.session() as s:
        assert repo.get_biopsy(s, ids["biopsy"]) is not None
        assert len(repo.list_audit(s, target="store")) == 1


# -- in process: the same faults injected, deterministically ------------------------------


def _enospc(*_a: object, **_kw: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device", "/secret/server/path")


def test_a_job_whose_records_cannot_be_written_still_ends(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every trace write fails: the loop is stopped (within ~1 s of failures), the job ends
    `failed` in memory and on its stream, the rig is free; while the database cannot take
    the end either, `GET /jobs/{id}` serves it from memory and a file keeps it; a restart
    records it from that file (not `interrupted`)."""
    settings = make_settings(tmp_path, shutdown_timeout_s=1.0)
    tokens = issue_tokens(settings)
    with running_app(settings, tokens) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        monkeypatch.setattr(job_records, "insert_trace", _enospc)
        monkeypatch.setattr(job_records.repo, "update_job_state", _enospc)
        body = {
            "strategy": "paper",
            "control_step_s": 0.01,
            "max_iterations": 1000,
            "k_diverging": 100,
        }
        job_id = api.post(
            f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=body
        ).json()["id"]
        events = follow_events(api, job_id)
        end = events[-1]["data"]
        assert (events[-1]["event"], end["state"]) == ("state", "failed")
        assert end["reason"].startswith(
            "the job's record could not be stored, so the robot was stopped: the data disk is full"
        )
        assert "/secret" not in end["reason"]
        assert [e["id"] for e in events] == list(range(1, len(events) + 1))
        assert api.get(f"/api/v1/jobs/{job_id}", role="viewer").json()["state"] == "failed"
        assert len(api.get(f"/api/v1/jobs/{job_id}/trace").json()["rows"]) == end["iteration"]
        assert api.get("/api/v1/devices").json()["busy"] is None
        # A resumed stream is rebuilt from memory, identical.
        assert follow_events(api, job_id, last_event_id=2) == events[2:]
        with open_database(tmp_path) as db, db.session() as s:
            assert repo.get_job(s, job_id).state == "queued"  # nothing written
        kept = tmp_path / "pending-job-ends" / f"job-{job_id}.json"
        wait_for("the end kept in a file", kept.exists, timeout_s=10)
        # The process stops (retrying for 1 s) before the database recovers: the next start
        # records the end.
    monkeypatch.undo()
    with running_app(settings, tokens) as api:
        job = api.get(f"/api/v1/jobs/{job_id}").json()
        assert job["state"] == "failed"
        assert "the data disk is full" in job["reason"]
        assert "recorded at the next start" in job["reason"]
        assert not kept.exists()


def test_the_end_is_written_once_the_database_recovers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = make_settings(tmp_path, shutdown_timeout_s=1.0)
    with running_app(settings) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        real = job_records.repo.update_job_state
        failing = {"on": True}

        def flaky(*a: object, **kw: object) -> object:
            if failing["on"] and kw.get("state") not in (None, "running", JobState.RUNNING):
                raise sa_exc.OperationalError(
                    "UPDATE", {}, sqlite3.OperationalError("database or disk is full")
                )
            return real(*a, **kw)

        monkeypatch.setattr(job_records.repo, "update_job_state", flaky)
        job_id = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims").json()["id"]
        end = follow_events(api, job_id)[-1]["data"]
        assert end["state"] == "converged"
        assert api.get(f"/api/v1/jobs/{job_id}").json()["state"] == "converged"  # from memory
        with open_database(tmp_path) as db, db.session() as s:
            assert repo.get_job(s, job_id).state == "running"
        failing["on"] = False
        assert api.ctx.writer.flush(15)
        with open_database(tmp_path) as db, db.session() as s:
            stored = repo.get_job(s, job_id)
            assert stored.state == "converged"
            assert stored.followup_biopsy_id == end["followup_biopsy_id"]
            assert len(repo.get_trace(s, stored)) == end["iteration"]
        assert api.ctx.runner.held(job_id) is None  # the store serves it again
        assert follow_events(api, job_id)[-1]["data"] == end


def test_storage_errors_are_problems_without_server_paths(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with running_app(make_settings(tmp_path)) as api:
        monkeypatch.setattr(patients_router.repo, "create_patient", _enospc)
        r = api.post("/api/v1/patients", role="lims", json={"external_id": "P-1"})
        problem = assert_problem(r, 507)
        assert "the data disk is full" in problem["detail"] and "/secret" not in r.text
        r = api.post("/api/v1/patients", role="admin", json={"external_id": "P-1"})
        assert "/secret/server/path" in assert_problem(r, 507)["detail"]  # admins see it

        def read_only(*_a: object, **_kw: object) -> None:
            orig = sqlite3.OperationalError("attempt to write a readonly database")
            raise sa_exc.OperationalError("INSERT", {}, orig)

        monkeypatch.setattr(patients_router.repo, "create_patient", read_only)
        r = api.post("/api/v1/patients", role="lims", json={"external_id": "P-1"})
        assert "read-only" in assert_problem(r, 503)["detail"]
        assert r.headers["retry-after"]


@pytest.mark.parametrize(
    ("exc", "kind"),
    [
        (OSError(errno.ENOSPC, "x"), "no-space"),
        (OSError(errno.EROFS, "x"), "read-only"),
        (OSError(errno.EACCES, "x"), "read-only"),
        (
            sa_exc.OperationalError("s", {}, sqlite3.OperationalError("database or disk is full")),
            "no-space",
        ),
        (
            sa_exc.OperationalError(
                "s", {}, sqlite3.OperationalError("attempt to write a readonly database")
            ),
            "read-only",
        ),
        (RuntimeError("wrapped"), None),
        (FileExistsError(errno.EEXIST, "x"), None),
    ],
)
def test_storage_faults_are_classified(exc: BaseException, kind: str | None) -> None:
    fault = storage_fault(exc)
    assert (fault.kind if fault else None) == kind
    outer = RuntimeError("outer")
    outer.__cause__ = exc
    assert storage_fault(outer) == fault


def test_a_delete_whose_commit_fails_puts_the_files_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        folder = tmp_path / "biopsies"
        (before,) = folder.iterdir()
        calls = {"n": 0}
        real_commit = repo_module.commit

        def full_commit(session: object) -> None:
            calls["n"] += 1
            raise sa_exc.OperationalError(
                "DELETE", {}, sqlite3.OperationalError("database or disk is full")
            )

        monkeypatch.setattr(repo_module, "commit", full_commit)
        r = api.delete(f"/api/v1/biopsies/{ids['biopsy']}")
        assert_problem(r, 507)
        assert calls["n"] == 2  # once, then once more with the reserve released
        assert [p.name for p in folder.iterdir()] == [before.name]  # renamed back
        assert not (tmp_path / ".octservo-reserve").exists()  # spent on the retry
        monkeypatch.setattr(repo_module, "commit", real_commit)
        assert api.get(f"/api/v1/biopsies/{ids['biopsy']}/volume").status_code == 200
        assert api.delete(f"/api/v1/biopsies/{ids['biopsy']}").status_code == 204
        assert list(folder.iterdir()) == []
        assert (tmp_path / ".octservo-reserve").exists()  # made again once space was freed


def test_a_closed_writer_never_writes_after_its_time() -> None:
    """``close(timeout_s)`` while a write is retried with its delay grown past that time: the
    write is not attempted once the time is up (it stays listed as not done), so a write
    never lands after its process let go of the store (CI once saw the end of a job written
    by the old server's thread after the test had mended the database)."""
    import threading
    import time

    from server.store.writer import StoreWriter

    mended = threading.Event()
    attempts: list[float] = []

    def write(session) -> None:
        attempts.append(time.monotonic())
        if not mended.is_set():
            raise OSError(28, "No space left on device")

    class Session:
        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            return None

    writer = StoreWriter(lambda: Session())  # type: ignore[arg-type]
    done = threading.Event()
    writer.submit(write, what="the end of job 1", on_written=done.set)
    while len(attempts) < 6:  # the retry delay has doubled to ~1.6 s
        time.sleep(0.05)
    t0 = time.monotonic()
    writer.close(timeout_s=0.2)
    closed_s = time.monotonic() - t0
    mended.set()
    time.sleep(2.5)  # past the longest retry delay (2 s)
    assert not done.is_set() and all(a <= t0 + 0.2 + 0.05 for a in attempts), (attempts, t0)
    assert closed_s < 1.0
    assert writer.backlog() == 1  # listed as not done
