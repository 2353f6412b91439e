"""A lab (issue 13's Show): two ``octservo serve`` processes, rigs ``rig-a`` and ``rig-b``, on
one PostgreSQL database and one S3 bucket (moto on loopback). A reference taken on rig A is
repositioned to on rig B (which fetches its files from the bucket), one LIMS token sees
both rigs' work through either server, and a restart of rig A interrupts only rig A's jobs.
"""

from __future__ import annotations

import time
from pathlib import Path

import httpx
from conftest import S3Server
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.pg_server import PgServer
from kits.served import served, stop_process

from server.store import JobState, open_database
from server.store import repository as repo
from server.store.archive import Archive

JOB_TIMEOUT_S = 120.0


def _lab_args(rig_id: str, db_url: str, store_url: str) -> list[str]:
    return ["--rig-id", rig_id, "--database-url", db_url, "--store-url", store_url]


def _wait_ended(c: httpx.Client, job_id: int) -> dict:
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while time.monotonic() < deadline:
        job = c.get(f"/api/v1/jobs/{job_id}").json()
        assert "state" in job, job
        if job["state"] not in ("queued", "running"):
            return job  # type: ignore[no-any-return]
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} did not end in {JOB_TIMEOUT_S} s")


def _running_job(db_url: str, data_dir: Path, *, reference_id: int, rig_id: str) -> int:
    """A job an earlier process of ``rig_id`` left running (killed mid-job)."""
    with open_database(data_dir, db_url) as db, db.session() as s:
        ref = repo.get_biopsy(s, reference_id)
        job = repo.create_job(s, reference_biopsy=ref, params={}, created_by="lims", rig_id=rig_id)
        repo.update_job_state(s, job, state=JobState.RUNNING)
        return job.id


# In the default run, as issue 13 asks of CI: three `serve` starts and a repositioning (~90 s
# on a loaded 2-core machine, less on a quiet one).
def test_two_rigs_share_one_postgresql_and_one_bucket(
    tmp_path: Path, pg: PgServer, s3: S3Server
) -> None:
    db_url = pg.new_database()
    store_url = f"s3://{s3.new_bucket()}/lab"
    with (
        served(
            tmp_path / "a", database_url=db_url, extra_args=_lab_args("rig-a", db_url, store_url)
        ) as a,
        served(
            tmp_path / "b",
            database_url=db_url,
            extra_args=_lab_args("rig-b", db_url, store_url),
            issue_tokens=False,
        ) as b,
    ):  # fmt: skip
        b.tokens = a.tokens  # one database, one token table: a's tokens open both
        ids = prepare_reference(a, external_id="LAB-1")
        lims_a, lims_b = a.client("lims"), b.client("lims")
        ref = lims_b.get(f"/api/v1/biopsies/{ids['biopsy']}").json()
        assert ref["rig_id"] == "rig-a"  # rig B's server lists rig A's reference

        # Rig B: the sample goes onto its mount, near the pose, and B repositions to A's
        # reference (its cloud and volume come from the bucket, checked).
        with b.client("operator") as op:
            pose = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
            assert op.post("/api/v1/sim/placement", json=pose).status_code == 200
        r = lims_b.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json={})
        assert r.status_code == 202, r.text
        job = _wait_ended(lims_b, r.json()["id"])
        assert (job["state"], job["rig_id"]) == ("converged", "rig-b"), job
        assert (b.data_dir / "biopsies").is_dir()  # B fetched A's reference folder

        # One LIMS client, either server: both rigs' biopsies and jobs.
        for c in (lims_a, lims_b):
            jobs = {j["id"]: j for j in c.get("/api/v1/jobs").json()["items"]}
            assert jobs[job["id"]]["rig_id"] == "rig-b"
            followup = c.get(f"/api/v1/biopsies/{job['followup_biopsy_id']}").json()
            assert (followup["rig_id"], followup["reference_biopsy_id"]) == ("rig-b", ids["biopsy"])
        # Both biopsies are published in the bucket.
        archive = Archive(store_url)
        assert len(archive.folders("biopsies")) == 2
        assert all(archive.manifest(f"biopsies/{f}") for f in archive.folders("biopsies"))

        # Rig A's process dies with a job running; so did an earlier one of rig B's.
        left_a = _running_job(db_url, a.data_dir, reference_id=ids["biopsy"], rig_id="rig-a")
        left_b = _running_job(db_url, a.data_dir, reference_id=ids["biopsy"], rig_id="rig-b")
        stop_process(a.process)
        with served(
            a.data_dir,
            database_url=db_url,
            extra_args=_lab_args("rig-a", db_url, store_url),
            issue_tokens=False,
        ) as a2:
            a2.tokens = a.tokens
            with a2.client("lims") as c:
                assert c.get(f"/api/v1/jobs/{left_a}").json()["state"] == "interrupted"
                assert c.get(f"/api/v1/jobs/{left_b}").json()["state"] == "running"  # not a's
                assert c.get(f"/api/v1/jobs/{job['id']}").json()["state"] == "converged"
                ready = c.get("/readyz").json()
                assert ready["checks"] == {"database": "ok", "store": "ok", "rig": "ok"}
            metrics = a2.client("viewer").get("/metrics").text
            assert 'octservo_jobs{rig="rig-a",state="interrupted"} 1.0' in metrics
        lims_a.close()
        lims_b.close()
