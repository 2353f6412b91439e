"""``octservo backup`` / ``restore`` on a data dir (issue 26): on each backend (SQLite's
online backup API; PostgreSQL's pg_dump of one exported snapshot) a backup restores into a
new data dir with every row and every biopsy file as they were; a damaged file, a missing
file, a missing or damaged manifest, or a target that holds files are refused in words
naming what is wrong, with nothing written; with an archive (a folder standing in for S3)
the objects are listed with their SHA-256, not copied, and a restore checks them there."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from kits.served import cli
from kits.store_kit import _biopsy, _volume

from server.store import open_database
from server.store import repository as repo
from server.store.archive import MANIFEST_NAME as MANIFEST_NAME_ARCHIVE
from server.store.archive import Archive, attach
from server.store.backup import backup
from server.store.backup_manifest import MANIFEST_NAME, BackupError
from server.store.db import head_revision
from server.store.restore import restore


def _data_dir(root: Path, database_url: str | None) -> tuple[Path, int, int]:
    """A data dir with a reference, a follow-up, a traced job and the admin token file."""
    db = open_database(root / "d", database_url)
    ref, _ = _biopsy(db)
    followup, _ = _biopsy(db, seed=1, role="follow-up", ref=ref)
    with db.session() as s:
        job = repo.create_job(s, reference_biopsy=ref, params={"method": "pca"}, created_by="l")
        repo.update_job_state(s, job, state="running")
        repo.update_job_state(s, job, state="converged", followup_biopsy=followup)
        repo.create_token(s, name="lims", role="lims")
        repo.create_site(
            s, biopsy=ref, label="margin", center_mm=(4.0, 4.5), radius_mm=0.5, actor="op"
        )
    (db.data_dir / "admin-token").write_text("secret\n")
    db.close()
    return root / "d", ref.id, job.id


def _no_leftovers(folder: Path) -> None:
    assert [
        p.name for p in folder.iterdir() if ".restoring-" in p.name or ".partial-" in p.name
    ] == []


def test_a_backup_restores_every_row_and_file(
    tmp_path: Path, database_url: str | None, request: pytest.FixtureRequest
) -> None:
    data_dir, ref_id, job_id = _data_dir(tmp_path, database_url)
    done = backup(data_dir=data_dir, to=tmp_path / "b", database_url=database_url)
    assert (done.n_biopsies, done.archived) == (2, False)
    manifest = json.loads((tmp_path / "b" / MANIFEST_NAME).read_text())
    assert manifest["database"]["alembic_revision"] == head_revision()
    assert all(len(e["sha256"]) == 64 for e in manifest["files"].values())
    assert "data/admin-token" in manifest["files"]
    target_url = request.getfixturevalue("pg").new_database() if database_url else None
    restore(source=tmp_path / "b", data_dir=tmp_path / "r", database_url=target_url)
    _no_leftovers(tmp_path)
    db = open_database(tmp_path / "r", target_url)
    with db.session() as s:
        ref = repo.get_biopsy(s, ref_id)
        job = repo.get_job(s, job_id)
        assert (job.state, job.followup_biopsy_id) == ("converged", ref_id + 1)
        assert repo.lookup_token(s, "nope") is None
        assert s.scalar(sa.text("SELECT count(*) FROM api_token")) == 1
        (site,) = repo.list_sites(s, ref_id)  # the sites' table too (issue 23)
        assert (site.label, site.center_x_mm, site.radius_mm) == ("margin", 4.0, 0.5)
    np.testing.assert_array_equal(repo.open_biopsy_volume(ref, db.data_dir).data, _volume().data)
    assert (db.data_dir / "admin-token").read_text() == "secret\n"
    assert (db.data_dir / "admin-token").stat().st_mode & 0o777 == 0o600
    db.close()


def _one_backup(tmp_path: Path) -> Path:
    data_dir, _, _ = _data_dir(tmp_path, None)
    backup(data_dir=data_dir, to=tmp_path / "b")
    return tmp_path / "b"


def test_a_damaged_or_partial_backup_is_refused_naming_the_file(tmp_path: Path) -> None:
    source = _one_backup(tmp_path)
    manifest = json.loads((source / MANIFEST_NAME).read_text())
    cloud = next(rel for rel in manifest["files"] if rel.endswith("cloud.ply"))
    damaged = tmp_path / "damaged"
    shutil.copytree(source, damaged)
    raw = bytearray((damaged / cloud).read_bytes())
    raw[-1] ^= 0xFF
    (damaged / cloud).write_bytes(bytes(raw))
    with pytest.raises(
        BackupError, match=rf"{re.escape(str(damaged / cloud))} is damaged: .*nothing was restored"
    ):
        restore(source=damaged, data_dir=tmp_path / "r1")
    partial = tmp_path / "partial"
    shutil.copytree(source, partial)
    chunk = next(rel for rel in manifest["files"] if "volume.ome.zarr" in rel)
    (partial / chunk).unlink()
    with pytest.raises(
        BackupError, match=rf"incomplete: {re.escape(str(partial / chunk))} is missing"
    ):
        restore(source=partial, data_dir=tmp_path / "r2")
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()
    _no_leftovers(tmp_path)


def test_a_backup_without_its_manifest_is_refused(tmp_path: Path) -> None:
    source = _one_backup(tmp_path)
    (source / MANIFEST_NAME).write_text('{"format": "octservo-backup", "format_')
    with pytest.raises(BackupError, match=r"manifest\.json is damaged"):
        restore(source=source, data_dir=tmp_path / "r")
    (source / MANIFEST_NAME).unlink()
    # Through the command line: one sentence, exit status 2.
    done = cli("restore", "--from", str(source), "--data-dir", str(tmp_path / "r"))
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(f"octservo restore: {source} has no manifest.json: it is not")
    assert "Traceback" not in done.stderr and not (tmp_path / "r").exists()


def test_nothing_is_overwritten(tmp_path: Path) -> None:
    source = _one_backup(tmp_path)
    with pytest.raises(BackupError, match="already exists; back up into a new folder"):
        backup(data_dir=tmp_path / "d", to=source)
    with pytest.raises(BackupError, match="already holds files; restore into a new data dir"):
        restore(source=source, data_dir=tmp_path / "d")
    with pytest.raises(BackupError, match="there is no database"):
        backup(data_dir=tmp_path / "b", to=tmp_path / "b2")  # a folder, not a data dir


@pytest.fixture(params=["folder", "s3"])
def archive_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A folder standing in for S3, and moto's S3 (``conftest``)."""
    if request.param == "folder":
        return (tmp_path / "archive").as_uri()
    return f"s3://{request.getfixturevalue('s3').new_bucket()}/lab-1"


def test_with_an_archive_objects_are_listed_and_checked_not_copied(
    tmp_path: Path, archive_url: str
) -> None:
    url = archive_url
    archive = Archive(url)
    db = open_database(tmp_path / "d")
    attach(db.data_dir, archive)
    try:
        ref, _ = _biopsy(db)
    finally:
        attach(db.data_dir, None)
        db.close()
    done = backup(data_dir=tmp_path / "d", to=tmp_path / "b", store_url=url)
    assert done.archived
    manifest = json.loads((tmp_path / "b" / MANIFEST_NAME).read_text())
    assert not [rel for rel in manifest["files"] if "biopsies/" in rel]  # listed, not copied
    (folder,) = manifest["archive"]["folders"].values()
    assert folder["biopsy_id"] == ref.id and "cloud.ply" in folder["files"]
    restore(source=tmp_path / "b", data_dir=tmp_path / "r", store_url=url)
    # An archived object changed since: the restore says which biopsy, and writes nothing.
    rel_dir = Path(ref.volume_path).parent.as_posix()
    m = archive.manifest(rel_dir)
    assert m is not None
    m["files"]["cloud.ply"]["sha256"] = "0" * 64
    archive.fs.pipe_file(archive.key(f"{rel_dir}/{MANIFEST_NAME_ARCHIVE}"), json.dumps(m).encode())
    with pytest.raises(BackupError, match=rf"biopsy {ref.id}'s archived folder .* is changed"):
        restore(source=tmp_path / "b", data_dir=tmp_path / "r2", store_url=url)
    assert not (tmp_path / "r2").exists()


def test_without_pg_dump_a_postgresql_backup_is_refused_in_words(
    tmp_path: Path, pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    _data_dir(tmp_path, pg_url)
    monkeypatch.setenv("PATH", str(tmp_path / "no-such-bin"))
    with pytest.raises(BackupError, match=r"pg_dump is not installed.*apt-get install postgresql"):
        backup(data_dir=tmp_path / "d", to=tmp_path / "b", database_url=pg_url)
    assert not (tmp_path / "b").exists()
    _no_leftovers(tmp_path)


def test_a_backup_of_a_newer_schema_is_refused_in_words(tmp_path: Path) -> None:
    source = _one_backup(tmp_path)
    manifest = json.loads((source / MANIFEST_NAME).read_text())
    manifest["database"]["alembic_revision"] = "0099"
    (source / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(BackupError, match="revision '0099', which this octservo does not know"):
        restore(source=source, data_dir=tmp_path / "r")
    assert not (tmp_path / "r").exists()
