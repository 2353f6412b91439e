"""Migration 0007: a job's ``sample_id``, ``patient_id`` and ``rig_time_s``, filled in for
the jobs of an older database (its reference's sample and patient, its last trace row's rig
time), on each backend; and undone by its downgrade."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from kits.store_kit import _biopsy

from server.store import open_database
from server.store import repository as repo
from server.store.db import alembic_config, current_revision, head_revision, upgrade


def _row(i: int, rig_time_s: float | None) -> dict[str, object]:
    extra = {} if rig_time_s is None else {"rig_time_s": rig_time_s}
    return {
        "iteration": i,
        "time_s": 0.1 * i,
        "T_oct_sample": [[float(r == c) for c in range(4)] for r in range(4)],
        "error": [0.1] * 6,
        "v_c": [0.0] * 6,
        "robot_q": [0.0] * 6,
        "n_points": 100,
        "timings_s": {},
        **extra,
    }


def test_older_jobs_get_their_sample_patient_and_rig_time(
    tmp_path: Path, database_url: str | None
) -> None:
    db = open_database(tmp_path / "d", database_url)
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        traced = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        repo.append_trace(s, traced, [_row(0, 2.5), _row(1, 4.75)])
        untraced = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        sample_id = biopsy.sample_id
        patient_id = repo.get_sample(s, sample_id).patient_id
    with db.session() as s:
        assert repo.get_job(s, traced.id).rig_time_s == 4.75  # kept as rows are stored
    with db.engine.begin() as conn:
        command.downgrade(alembic_config(connection=conn), "0006")
    with db.engine.connect() as conn:
        columns = {c["name"] for c in sa.inspect(conn).get_columns("servo_job")}
    assert not {"sample_id", "patient_id", "rig_time_s"} & columns
    upgrade(db.engine)
    with db.engine.connect() as conn:  # a table rebuild on SQLite would cascade to them
        assert conn.scalar(sa.text("SELECT count(*) FROM trace_row")) == 2
    assert current_revision(db.engine) == head_revision()  # 0007 and every one after
    with db.session() as s:
        for job_id, rig_time_s in ((traced.id, 4.75), (untraced.id, None)):
            job = repo.get_job(s, job_id)
            assert (job.sample_id, job.patient_id, job.rig_time_s) == (
                sample_id,
                patient_id,
                rig_time_s,
            )
    db.close()
