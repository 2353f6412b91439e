"""Backup and restore of a running server (issue 26): ``octservo backup`` of a live
``octservo serve`` with a reference while a job writes its trace, ``octservo restore`` into a
fresh data dir, that dir served, and a repositioning to the restored reference converges.
The server went on while the backup ran (its job kept iterating), and the job caught running
in the snapshot comes back ``interrupted``, as after any stop of its server."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.served import cli, served

pytestmark = pytest.mark.faults

#: Slow and steady: the job keeps writing trace rows while the backup is taken.
SLOW = {"strategy": "paper", "control_step_s": 0.01, "max_iterations": 1000, "k_diverging": 100}
JOB_TIMEOUT_S = 120.0


def _place(client: object, pose: tuple[float, ...]) -> None:
    body = {"translation_mm": pose[:3], "rotation_deg": pose[3:]}
    assert client.post("/api/v1/sim/placement", json=body).status_code == 200  # type: ignore[attr-defined]


def test_a_running_servers_backup_restores_and_repositions(tmp_path: Path) -> None:
    with served(tmp_path / "d1") as s1, s1.client("operator") as op:
        ids = prepare_reference(s1, external_id="PAT-BACKUP")
        _place(op, NEAR_POSE)
        r = op.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json=SLOW)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        while op.get(f"/api/v1/jobs/{job_id}").json()["iteration"] < 3:
            time.sleep(0.1)
        before = op.get(f"/api/v1/jobs/{job_id}").json()["iteration"]
        done = cli("backup", "--data-dir", str(s1.data_dir), "--to", str(tmp_path / "b"))
        assert done.returncode == 0, done.stderr
        assert "the files of 1 biopsy (copied)" in done.stdout, done.stdout
        print(done.stdout)
        during = op.get(f"/api/v1/jobs/{job_id}").json()
        assert during["state"] == "running" and during["iteration"] > before  # it went on
        assert op.get("/readyz").status_code == 200
        assert op.post(f"/api/v1/jobs/{job_id}/stop").status_code == 200
        tokens = s1.tokens
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert [b["id"] for b in manifest["biopsies"]] == [ids["biopsy"]]

    done = cli("restore", "--from", str(tmp_path / "b"), "--data-dir", str(tmp_path / "d2"))
    assert done.returncode == 0, done.stderr
    with served(tmp_path / "d2", issue_tokens=False) as s2:
        s2.tokens.update(tokens)  # the tokens came back with the database
        with s2.client("lims") as lims, s2.client("operator") as op2:
            assert lims.get(f"/api/v1/jobs/{job_id}").json()["state"] == "interrupted"
            reference = lims.get(f"/api/v1/biopsies/{ids['biopsy']}").json()
            assert reference["role"] == "reference"
            _place(op2, NEAR_POSE)
            r = lims.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json={})
            assert r.status_code == 202, r.text
            job = r.json()
            deadline = time.monotonic() + JOB_TIMEOUT_S
            while job["state"] not in ("converged", "failed", "stopped", "interrupted"):
                assert time.monotonic() < deadline, job
                time.sleep(0.25)
                job = lims.get(f"/api/v1/jobs/{job['id']}").json()
            assert job["state"] == "converged", job
            assert job["patient_id"] == ids["patient"]
            volume = lims.get(f"/api/v1/biopsies/{ids['biopsy']}/volume")
            assert volume.status_code == 200 and volume.content[:2] == b"PK"
