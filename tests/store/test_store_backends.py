"""The store on SQLite and on PostgreSQL alike: two engines (two servers) on one database
racing for an Idempotency-Key or for a job's end get one winner, long keyed paths fit the
columns PostgreSQL enforces, and CI has a PostgreSQL to run all this on."""

from __future__ import annotations

import functools
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from conftest import postgres_unavailable, required
from kits.store_kit import _biopsy

from server.store import JobState, JobStateError, open_database
from server.store import idempotency as idem
from server.store import repository as repo
from server.store.db import Database, current_revision, default_url, head_revision
from server.store.models import AuditEvent

ROUNDS = 6


def test_ci_has_postgresql() -> None:
    """Where CI asks for PostgreSQL (``OCTSERVO_REQUIRE_POSTGRES=1``), it is there: the
    PostgreSQL cases of the store and API tests never silently skip in CI."""
    why = postgres_unavailable()
    if why is None:
        return
    if required("postgres"):
        pytest.fail(f"CI needs PostgreSQL for the store tests: {why}")
    pytest.skip(why)


@pytest.fixture
def two_servers(tmp_path: Path, database_url: str | None) -> Iterator[tuple[Database, Database]]:
    """Two engines on one database, as two ``octservo serve`` processes would have."""
    (tmp_path / "shared").mkdir()
    a = open_database(tmp_path / "a", database_url or default_url(tmp_path / "shared"))
    b = open_database(tmp_path / "b", a.url)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def _race(*calls: Callable[[], Any]) -> list[Any]:
    """Run ``calls`` at once (one thread each, released together); their results or errors."""
    barrier = threading.Barrier(len(calls))
    results: list[Any] = [None] * len(calls)

    def run(i: int) -> None:
        barrier.wait()
        try:
            results[i] = calls[i]()
        except Exception as exc:
            results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(calls))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return results


def _claim(db: Database, key: str, *, path: str = "/api/v1/patients") -> idem.Claim:
    with db.session() as s:
        return idem.claim_key(
            s, token_hash="t" * 64, key=key, method="POST", path=path,
            request_sha256="0" * 64, ttl_s=3600.0,
        )  # fmt: skip


def test_an_idempotency_key_race_has_one_winner(two_servers: tuple[Database, Database]) -> None:
    a, b = two_servers
    for i in range(ROUNDS):
        key = f"lims-race-{i}"
        results = _race(functools.partial(_claim, a, key), functools.partial(_claim, b, key))
        assert not [r for r in results if isinstance(r, Exception)], results
        winners = [r for r in results if r.record_id is not None]
        assert len(winners) == 1, results
        (loser,) = [r for r in results if r.record_id is None]
        assert loser.in_progress  # the winner has not answered yet
        # Once the winner recorded its response, the other server replays it.
        with a.session() as s:
            idem.complete_key(s, winners[0].record_id, idem.StoredResponse(201, [], b"{}"))
        again = _claim(b, key)
        assert again.response == idem.StoredResponse(201, [], b"{}")
    with a.session() as s:
        n = s.scalar(sa.select(sa.func.count()).select_from(idem.IdempotencyRecord))
    assert n == ROUNDS


def test_a_job_end_race_has_one_winner(two_servers: tuple[Database, Database]) -> None:
    """The loop ending a job on one server, a stop through another: one state, one audit."""
    a, b = two_servers
    biopsy, _ = _biopsy(a)
    for _ in range(ROUNDS):
        with a.session() as s:
            job = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
            repo.update_job_state(s, job, state="running")

        def end(db: Database, state: str, job_id: int) -> JobState:
            with db.session() as s:
                return repo.update_job_state(s, repo.get_job(s, job_id), state=state).state

        results = _race(
            functools.partial(end, a, "converged", job.id),
            functools.partial(end, b, "stopped", job.id),
        )
        won = [r for r in results if isinstance(r, JobState)]
        lost = [r for r in results if isinstance(r, JobStateError)]
        assert (len(won), len(lost)) == (1, 1), results
        with b.session() as s:
            assert repo.get_job(s, job.id).state == won[0]
            ends = s.scalars(
                sa.select(AuditEvent.action).where(
                    AuditEvent.target == f"job/{job.id}",
                    AuditEvent.action.in_(["job.converged", "job.stopped"]),
                )
            ).all()
        assert ends == [f"job.{won[0].value}"]


def test_a_long_keyed_path_fits_and_replays(tmp_path: Path, database_url: str | None) -> None:
    """A POST's path and query are kept for the key's check; PostgreSQL enforces the
    column's 500 characters, so a longer one is stored as a prefix and its digest."""
    long_path = "/api/v1/patients?" + "q=" + "x" * 2000
    other = long_path[:-1] + "y"
    with open_database(tmp_path / "d", database_url) as db:
        first = _claim(db, "k-long", path=long_path)
        assert first.record_id is not None
        with db.session() as s:
            idem.complete_key(s, first.record_id, idem.StoredResponse(200, [], b"ok"))
            stored = s.get(idem.IdempotencyRecord, first.record_id).path
        assert len(stored) <= idem.PATH_LENGTH
        assert stored.startswith("/api/v1/patients?q=xxx")
        assert _claim(db, "k-long", path=long_path).response is not None
        assert _claim(db, "k-long", path=other).mismatch  # same prefix, another request


def test_postgresql_keeps_aware_utc_times_and_json(pg_url: str, tmp_path: Path) -> None:
    """What PostgreSQL would change: a session in another time zone still reads UTC, JSON
    comes back as it went in, a biopsy's floats bit for bit."""
    engine = sa.create_engine(pg_url)
    with engine.begin() as conn:
        conn.exec_driver_sql(f"ALTER DATABASE {engine.url.database} SET timezone = 'Asia/Kolkata'")
    engine.dispose()
    with open_database(tmp_path / "d", pg_url) as db:
        biopsy, _ = _biopsy(db)
        with db.session() as s:
            assert s.execute(sa.text("SHOW timezone")).scalar() == "Asia/Kolkata"
            b = repo.get_biopsy(s, biopsy.id)
            assert b.acquired_at == biopsy.acquired_at
            assert b.acquired_at.utcoffset().total_seconds() == 0
            assert b.quality["eigen_ratios"] == [2.0, 3.0]
            np.testing.assert_array_equal(b.T_oct_sample, biopsy.T_oct_sample)
            assert b.role == "reference"


_OPEN = (
    "import sys; from server.store import open_database; open_database(sys.argv[1], sys.argv[2])"
)


def test_servers_starting_together_migrate_once(tmp_path: Path, pg_url: str) -> None:
    """A lab's servers started at once on an empty PostgreSQL database (two processes): each
    opens it. Without the migration's advisory lock one failed on a duplicate table type
    (SQLite, in the same case, on an existing ``alembic_version``: its lock file)."""
    url = pg_url
    root = Path(__file__).resolve().parents[2]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _OPEN, str(tmp_path / f"rig-{i}"), url],
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    with open_database(tmp_path / "check", url) as db:
        assert current_revision(db.engine) == head_revision()
