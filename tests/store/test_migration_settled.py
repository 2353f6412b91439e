"""Migration 0008: the ``settled`` state and a job's ``bound``, on a database with older jobs
and their traces (each backend): the upgrade keeps every job and trace row and lets a job end
``settled`` with its bound; before it the state's CHECK refuses ``settled``; the downgrade
makes settled jobs failed."""

from __future__ import annotations

from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic import command
from kits.store_kit import _biopsy

from server.store import open_database
from server.store import repository as repo
from server.store.db import alembic_config, current_revision, head_revision, upgrade
from server.store.models import JobState

BOUND = {
    "final_error_estimate": {"t_um": 4.0, "r_deg": 0.1},
    "bound95": {"t_um": 30.0, "r_deg": 0.45},
    "n_scans": 10,
    "changing": None,
}


def _row(i: int) -> dict[str, object]:
    return {
        "iteration": i,
        "time_s": 0.1 * i,
        "T_oct_sample": [[float(r == c) for c in range(4)] for r in range(4)],
        "error": [0.1] * 6,
        "v_c": [0.0] * 6,
        "robot_q": [0.0] * 6,
        "n_points": 100,
        "timings_s": {},
    }


def test_older_jobs_survive_and_a_job_can_end_settled(
    tmp_path: Path, database_url: str | None
) -> None:
    db = open_database(tmp_path / "d", database_url)
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        old = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        repo.append_trace(s, old, [_row(0), _row(1)])
        repo.update_job_state(s, old, state=JobState.RUNNING)
        repo.update_job_state(s, old, state=JobState.FAILED, reason="noisier than the tolerance")
        waiting = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        old_id, waiting_id = old.id, waiting.id
    with db.engine.begin() as conn:  # the database as 0007 left it
        command.downgrade(alembic_config(connection=conn), "0007")
    with db.engine.connect() as conn:
        assert "bound" not in {c["name"] for c in sa.inspect(conn).get_columns("servo_job")}
    with pytest.raises(sa.exc.IntegrityError), db.engine.begin() as conn:
        conn.execute(sa.text("UPDATE servo_job SET state = 'settled' WHERE id = :i"), {"i": old_id})

    upgrade(db.engine)
    assert current_revision(db.engine) == head_revision()
    with db.engine.connect() as conn:  # a table rebuild on SQLite would cascade to them
        assert conn.scalar(sa.text("SELECT count(*) FROM trace_row")) == 2
        if conn.dialect.name == "sqlite":  # its stored SQL edited in place: still sound
            assert conn.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
    with db.session() as s:
        job = repo.get_job(s, old_id)
        assert (job.state, job.reason, job.bound) == (
            JobState.FAILED,
            "noisier than the tolerance",
            None,
        )
        waiting = repo.get_job(s, waiting_id)
        repo.update_job_state(s, waiting, state=JobState.RUNNING)
        repo.update_job_state(s, waiting, state=JobState.SETTLED, reason="back within", bound=BOUND)
    with db.session() as s:
        job = repo.get_job(s, waiting_id)
        assert job.state is JobState.SETTLED and job.bound == BOUND

    with db.engine.begin() as conn:  # and back: a settled job is failed before 0008
        command.downgrade(alembic_config(connection=conn), "0007")
    with db.engine.connect() as conn:
        state = conn.scalar(sa.text("SELECT state FROM servo_job WHERE id = :i"), {"i": waiting_id})
        assert state == "failed"
        assert conn.scalar(sa.text("SELECT count(*) FROM trace_row")) == 2
    db.close()
