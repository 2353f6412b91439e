"""The sessions store: models, migrations, atomic OME-Zarr/PLY files, repository functions."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import sqlalchemy as sa
import zarr
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from kits.store_kit import VOXEL_UM, _biopsy, _volume

from server.core.files import atomic_write_dir, atomic_writer, sha256_tree, verify
from server.devices.files.omezarr import read_attrs, read_volume, write_volume
from server.devices.interfaces import Volume
from server.store import (
    Base,
    Biopsy,
    ConflictError,
    ImmutableBiopsyError,
    JobState,
    JobStateError,
    StoreIntegrityError,
    open_database,
)
from server.store import repository as repo
from server.store.clouds import read_ply, write_ply
from server.store.db import Database, current_revision, head_revision, mark_interrupted_jobs
from server.store.models import ApiToken, AuditEvent, ServoJob


@dataclasses.dataclass(frozen=True)
class _Record:
    """Shaped like the servo loop's IterationRecord."""

    iteration: int
    time_s: float
    T_oct_sample: npt.NDArray[np.float64]
    error: npt.NDArray[np.float64]
    v_c: npt.NDArray[np.float64]
    robot_q: npt.NDArray[np.float64]
    n_points: int
    step_scale: float
    timings_s: dict[str, float]


def _record(i: int) -> _Record:
    T = np.eye(4)
    T[:3, 3] = [1.0 + i, 2.0, 3.0]
    return _Record(
        iteration=i,
        time_s=0.5 * i,
        T_oct_sample=T,
        error=np.full(6, 1.0 / (i + 1)),
        v_c=np.arange(6.0) * i,
        robot_q=np.zeros(6),
        n_points=1000 + i,
        step_scale=1.0,
        timings_s={"acquire": 0.01, "control": 0.001},
    )


@pytest.fixture
def db(tmp_path: Path, database_url: str | None) -> Iterator[Database]:
    """The store on each backend: SQLite in the data dir, and PostgreSQL (``conftest``)."""
    database = open_database(tmp_path / "sessions", database_url)
    yield database
    database.close()


# -- files --------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_volume_round_trip_through_ome_zarr(tmp_path: Path, dtype: Any) -> None:
    vol = _volume(dtype=dtype)
    path = tmp_path / "v.ome.zarr"
    sha = write_volume(path, vol, chunks=(8, 4, 5))
    assert sha == sha256_tree(path)

    back = read_volume(path)
    assert back.data.dtype == vol.data.dtype
    np.testing.assert_array_equal(back.data, vol.data)
    assert back.data.flags.c_contiguous
    assert back.voxel_size_um == VOXEL_UM
    assert back.acquired_at == vol.acquired_at
    assert back.metadata == {"preset": "tiny", "seed": 0, "driver": "simulated"}

    ms = read_attrs(path)["multiscales"][0]
    assert ms["version"] == "0.4"
    assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"]
    assert {a["unit"] for a in ms["axes"]} == {"micrometer"}
    dx, dy, dz = VOXEL_UM
    transforms = ms["datasets"][0]["coordinateTransformations"]
    assert transforms[0] == {"type": "scale", "scale": [dz, dy, dx]}
    zarray = json.loads((path / "0" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2
    assert zarray["dimension_separator"] == "/"
    assert zarray["compressor"] is not None

    # A third party opening it with plain zarr sees the (z, y, x) array.
    group = zarr.open(str(path), mode="r")
    arr = group[ms["datasets"][0]["path"]]
    assert arr.shape == (20, 10, 12)
    assert arr[7, 3, 5] == vol.data[5, 3, 7]
    np.testing.assert_array_equal(arr[:, 2, :], vol.data[:, 2, :].T)


def test_volume_is_never_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "v.ome.zarr"
    write_volume(path, _volume(seed=1))
    with pytest.raises(FileExistsError):
        write_volume(path, _volume(seed=2))
    np.testing.assert_array_equal(read_volume(path).data, _volume(seed=1).data)


def test_ply_round_trip_is_exact_and_readable_by_open3d(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(500, 3))
    inten = rng.uniform(0, 255, size=500).astype(np.float32)
    path = tmp_path / "c.ply"
    write_ply(path, pts, intensity=inten)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud.points_mm, pts)
    np.testing.assert_array_equal(cloud.intensity, inten)
    assert cloud.colors is None
    assert "units mm, frame oct" in cloud.comments

    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(pcd.points), pts)


def test_ply_colors_and_empty_cloud(tmp_path: Path) -> None:
    rgb = np.array([[255, 0, 0], [0, 128, 255]], dtype=np.uint8)
    write_ply(tmp_path / "a.ply", np.ones((2, 3)), colors=rgb)
    np.testing.assert_array_equal(read_ply(tmp_path / "a.ply").colors, rgb)
    write_ply(tmp_path / "e.ply", np.empty((0, 3)))
    assert read_ply(tmp_path / "e.ply").points_mm.shape == (0, 3)


def test_atomic_writes_leave_nothing_when_the_writer_fails(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"

    def fail_midway(writer: Any) -> None:
        with writer as f:
            f.write(b"half of it")
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        fail_midway(atomic_writer(target))
    assert list(tmp_path.iterdir()) == []

    tree = tmp_path / "tree.ome.zarr"

    def fail_tree_midway(writer: Any) -> None:
        with writer as tmp:
            (tmp / "0").mkdir()
            (tmp / "0" / "chunk").write_bytes(b"x" * 100)
            raise RuntimeError("midway")

    with pytest.raises(RuntimeError, match="midway"):
        fail_tree_midway(atomic_write_dir(tree))
    assert list(tmp_path.iterdir()) == []

    with atomic_write_dir(tree) as tmp:
        (tmp / "a").write_bytes(b"complete")
    assert [p.name for p in tmp_path.iterdir()] == ["tree.ome.zarr"]
    assert (tree / "a").read_bytes() == b"complete"


def test_tree_hash_sees_content_renames_and_extra_files(tmp_path: Path) -> None:
    d = tmp_path / "d"
    (d / "sub").mkdir(parents=True)
    (d / "sub" / "a").write_bytes(b"1234")
    (d / "b").write_bytes(b"")
    h0 = sha256_tree(d)
    assert sha256_tree(d) == h0
    (d / "sub" / "a").rename(d / "sub" / "a2")
    h1 = sha256_tree(d)
    assert h1 != h0
    (d / "c").write_bytes(b"")
    assert sha256_tree(d) != h1
    verify(d, sha256_tree(d))


# -- repository and database ----------------------------------------------------------------


def test_sha256_mismatch_is_detected_after_tampering(db: Database) -> None:
    biopsy, pts = _biopsy(db)
    vol = repo.open_biopsy_volume(biopsy, db.data_dir)
    np.testing.assert_array_equal(vol.data, _volume().data)
    np.testing.assert_array_equal(repo.open_biopsy_cloud(biopsy, db.data_dir).points_mm, pts)

    ply = db.data_dir / biopsy.cloud_path
    raw = bytearray(ply.read_bytes())
    raw[-1] ^= 0x01
    ply.write_bytes(bytes(raw))
    with pytest.raises(StoreIntegrityError, match=r"changed after it was recorded.*SHA-256"):
        repo.open_biopsy_cloud(biopsy, db.data_dir)

    chunk = next(p for p in (db.data_dir / biopsy.volume_path / "0").rglob("*") if p.is_file())
    chunk.write_bytes(chunk.read_bytes() + b"\0")
    with pytest.raises(StoreIntegrityError, match="changed after it was recorded"):
        repo.open_biopsy_volume(biopsy, db.data_dir)
    chunk.unlink()
    with pytest.raises(StoreIntegrityError, match="changed"):
        repo.open_biopsy_volume(biopsy, db.data_dir)
    ply.unlink()
    with pytest.raises(StoreIntegrityError, match="missing"):
        repo.open_biopsy_cloud(biopsy, db.data_dir)


def test_failed_insert_removes_the_bulk_files(db: Database) -> None:
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        sample = repo.get_sample(s, biopsy.sample_id)
        s.expunge(sample)
        sample.id = 999  # no such sample: the foreign key fails at insert time
        with pytest.raises(sa.exc.IntegrityError):
            repo.create_biopsy(
                s,
                sample=sample,
                role="reference",
                volume=_volume(seed=5),
                cloud_points=np.zeros((3, 3)),
                T_oct_sample=np.eye(4),
                robot_q=np.zeros(6),
                quality={},
                device_settings={},
                acquired_by="operator-1",
                data_dir=db.data_dir,
            )
        assert len(repo.list_biopsies(s)) == 1
    # Only the first biopsy's directory is left, no half-written siblings.
    assert [p.name for p in (db.data_dir / "biopsies").iterdir()] == [
        Path(biopsy.volume_path).parent.name
    ]


def test_biopsy_rows_cannot_be_updated(db: Database) -> None:
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        b = repo.get_biopsy(s, biopsy.id)
        b.n_points = 1
        with pytest.raises(ImmutableBiopsyError):
            s.commit()
        s.rollback()
        with pytest.raises(ImmutableBiopsyError):
            s.execute(sa.update(Biopsy).where(Biopsy.id == biopsy.id).values(n_points=2))
    with db.session() as s:
        assert repo.get_biopsy(s, biopsy.id).n_points == 50


def test_reopened_database_keeps_everything(tmp_path: Path, database_url: str | None) -> None:
    data_dir = tmp_path / "sessions"
    db = open_database(data_dir, database_url)
    biopsy, pts = _biopsy(db)
    followup, _ = _biopsy(db, seed=1, role="follow-up", ref=biopsy)
    with db.session() as s:
        job = repo.create_job(
            s, reference_biopsy=biopsy, params={"method": "pca", "lambda_t": 3.0}, created_by="lims"
        )
        repo.update_job_state(s, job, state="running")
        repo.append_trace(s, job, [_record(0), _record(1)])
        repo.update_job_state(s, job, state="converged", reason="ok", followup_biopsy=followup)
        secret = repo.create_token(s, name="op", role="operator")
    db.close()

    db2 = open_database(data_dir, database_url)  # a new engine over the same store
    with db2.session() as s:
        (patient,) = repo.list_patients(s, external_id="P-0")
        assert patient.created_at.tzinfo == dt.UTC
        (sample,) = patient.samples
        assert [b.role for b in sample.biopsies] == ["reference", "follow-up"]
        b = repo.get_biopsy(s, biopsy.id)
        assert b.acquired_at == _volume().acquired_at
        assert b.quality == {
            "n_points": 50,
            "eigen_ratios": [2.0, 3.0],
            "touches_fov_border": False,
        }
        assert b.device_settings["voxel_size_um"] == list(VOXEL_UM)
        np.testing.assert_array_equal(np.asarray(b.T_oct_sample)[:3, 3], [4.0, 4.5, 1.2])
        np.testing.assert_array_equal(repo.open_biopsy_cloud(b, data_dir).points_mm, pts)
        j = repo.get_job(s, job.id)
        assert (j.state, j.reason, j.iteration, j.followup_biopsy_id) == (
            JobState.CONVERGED,
            "ok",
            2,
            followup.id,
        )
        assert j.started_at <= j.ended_at
        assert j.ended_at.tzinfo == dt.UTC
        assert j.error == [0.5] * 6
        trace = repo.get_trace(s, j)
        assert [r.iteration for r in trace] == [0, 1]
        assert trace[1].extra == {"step_scale": 1.0}
        assert trace[1].timings == {"acquire": 0.01, "control": 0.001}
        assert [r.iteration for r in repo.get_trace(s, j, since_iteration=0)] == [1]
        assert repo.lookup_token(s, secret).role == "operator"
        actions = [e.action for e in s.scalars(sa.select(AuditEvent).order_by(AuditEvent.id))]
        assert actions[:3] == ["patient.create", "sample.create", "biopsy.create"]
        assert "job.converged" in actions
    assert current_revision(db2.engine) == head_revision()
    db2.close()


def test_job_states_follow_the_lifecycle(db: Database) -> None:
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        job = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        with pytest.raises(JobStateError):
            repo.update_job_state(s, job, state="converged")  # never ran
        repo.update_job_state(s, job, state="running")
        repo.append_trace(s, job, [_record(0)])
        with pytest.raises(ConflictError):
            repo.append_trace(s, job, [_record(0)])  # iteration 0 is stored already
    # Another session (the loop's) holding a stale copy cannot override a stop.
    with db.session() as loop_s, db.session() as api_s:
        stale = repo.get_job(loop_s, job.id)
        repo.update_job_state(api_s, repo.get_job(api_s, job.id), state="stopped", reason="user")
        with pytest.raises(JobStateError, match="stopped"):
            repo.update_job_state(loop_s, stale, state="converged")
    with db.session() as s:
        j = repo.get_job(s, job.id)
        assert (j.state, j.reason, j.iteration) == ("stopped", "user", 1)


def test_mark_interrupted_jobs(db: Database) -> None:
    biopsy, _ = _biopsy(db)
    with db.session() as s:
        queued = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        running = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        done = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        repo.update_job_state(s, running, state="running")
        repo.update_job_state(s, done, state="running")
        repo.update_job_state(s, done, state="failed", reason="diverging")
    with db.session() as s:
        assert mark_interrupted_jobs(s) == 2
    with db.session() as s:
        states = {j.id: (j.state, j.reason) for j in s.scalars(sa.select(ServoJob))}
        assert states[done.id] == ("failed", "diverging")
        for job in (queued, running):
            state, reason = states[job.id]
            assert state == "interrupted"
            assert "server stopped" in reason
            # what to do, in words (it said only what happened)
            assert f"POST /api/v1/biopsies/{biopsy.id}/reposition" in reason
        assert "GET /api/v1/devices" in states[running.id][1]
        assert "before it moved" in states[queued.id][1]
        assert repo.get_job(s, running.id).ended_at is not None
        assert mark_interrupted_jobs(s) == 0


def test_delete_biopsy_needs_admin_and_removes_files(db: Database) -> None:
    biopsy, _ = _biopsy(db)
    followup, _ = _biopsy(db, seed=1, role="follow-up", ref=biopsy)
    with db.session() as s:
        job = repo.create_job(s, reference_biopsy=biopsy, params={}, created_by="lims")
        repo.update_job_state(s, job, state="running")
        repo.append_trace(s, job, [_record(0)])
        repo.update_job_state(s, job, state="converged", followup_biopsy=followup)
        with pytest.raises(PermissionError):
            repo.delete_biopsy(s, biopsy=biopsy, data_dir=db.data_dir, admin=False, actor="x")
        with pytest.raises(ConflictError, match="follow-ups"):
            repo.delete_biopsy(s, biopsy=biopsy, data_dir=db.data_dir, admin=True, actor="admin")
        repo.delete_biopsy(s, biopsy=followup, data_dir=db.data_dir, admin=True, actor="admin")
        assert repo.get_job(s, job.id).followup_biopsy_id is None
        repo.delete_biopsy(s, biopsy=biopsy, data_dir=db.data_dir, admin=True, actor="admin")
    with db.session() as s:
        assert repo.list_biopsies(s) == []
        assert repo.get_job(s, job.id) is None
        assert s.scalar(sa.select(sa.func.count()).select_from(sa.table("trace_row"))) == 0
    assert list((db.data_dir / "biopsies").iterdir()) == []


def test_duplicate_patient_is_a_conflict(db: Database) -> None:
    with db.session() as s:
        repo.create_patient(s, external_id="LIMS-7", actor="lims")
        with pytest.raises(ConflictError):
            repo.create_patient(s, external_id="LIMS-7", actor="lims")
        assert len(repo.list_patients(s)) == 1


def test_naive_timestamps_are_refused(db: Database) -> None:
    with db.session() as s:
        s.add(AuditEvent(at=dt.datetime(2024, 1, 1), actor="a", action="b", target="c"))
        with pytest.raises(sa.exc.StatementError, match="naive datetime"):
            s.commit()


def test_migrations_give_the_models_schema(tmp_path: Path, database_url: str | None) -> None:
    # `alembic upgrade head` on an empty database of each backend.
    db = Database(database_url or f"sqlite:///{tmp_path / 'empty.sqlite3'}")
    with db.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, Base.metadata) == []
        assert current_revision(db.engine) == head_revision()
        if db.engine.dialect.name == "sqlite":
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    db.close()


def test_tokens_are_stored_hashed(db: Database) -> None:
    with db.session() as s:
        secret = repo.create_token(s, name="lims-robot", role="lims", actor="admin")
        other = repo.create_token(s, name="viewer", role="viewer", actor="admin")
        token = repo.lookup_token(s, secret)
        assert token is not None
        assert (token.name, token.role) == ("lims-robot", "lims")
        assert token.token_hash == repo.hash_token(secret) != secret
        assert repo.lookup_token(s, secret + "x") is None
        assert repo.lookup_token(s, "") is None
        repo.revoke_token(s, token_id=token.id, actor="admin")
        assert repo.lookup_token(s, secret) is None
        assert repo.lookup_token(s, other).name == "viewer"
        assert [t.name for t in repo.list_tokens(s)] == ["viewer"]
        assert s.scalar(sa.select(sa.func.count()).select_from(ApiToken)) == 2
    if db.engine.dialect.name != "sqlite":
        # Every text the token table holds: the hashes are there, the secrets are not.
        with db.engine.connect() as conn:
            stored = "\n".join(
                str(v) for row in conn.exec_driver_sql("SELECT * FROM api_token") for v in row
            ).encode()
        db.close()
    else:
        db.close()  # checkpoints the WAL into the main file
        stored = b"".join(p.read_bytes() for p in db.data_dir.glob("octservo.sqlite3*"))
    assert repo.hash_token(secret).encode() in stored
    for s_ in (secret, other):
        assert s_.encode() not in stored


@pytest.mark.slow
def test_full_size_volume_round_trip(tmp_path: Path) -> None:
    from server.devices.presets import get_preset

    preset = get_preset("full")
    rng = np.random.default_rng(9)
    data = np.minimum(rng.exponential(6.0, size=preset.shape), 255).astype(np.uint8)
    vol = Volume(data=data, voxel_size_um=preset.voxel_size_um, acquired_at=dt.datetime.now(dt.UTC))
    path = tmp_path / "full.ome.zarr"
    sha = write_volume(path, vol)
    verify(path, sha)
    back = read_volume(path)
    np.testing.assert_array_equal(back.data, data)
    assert back.voxel_size_um == preset.voxel_size_um
