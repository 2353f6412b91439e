"""Biopsy files on a lab's archive (``server.store.archive``): an S3 bucket (moto's S3 on
loopback, started by ``conftest``) and a plain folder by URL. Written then published (the
manifest last, the row after), fetched and checked by a second rig, never half there."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
import zarr
from conftest import S3Server, s3_unavailable
from kits.store_kit import VOXEL_UM, _biopsy, _volume

from server.core.files import sha256_tree
from server.store import StoreIntegrityError, open_database
from server.store import repository as repo
from server.store.archive import MANIFEST_NAME, Archive, attach
from server.store.db import Database


@pytest.fixture(params=["s3", "folder"])
def archive_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "folder":
        return (tmp_path / "archive").as_uri()
    server: S3Server = request.getfixturevalue("s3")
    return f"s3://{server.new_bucket()}/lab-1"


@pytest.fixture
def rigs(tmp_path: Path, archive_url: str) -> Iterator[tuple[Database, Database, Archive]]:
    """Two rigs' data dirs on one database and one archive."""
    a = open_database(tmp_path / "rig-a")
    b = open_database(tmp_path / "rig-b", a.url)
    archive = Archive(archive_url)
    attach(a.data_dir, archive)
    attach(b.data_dir, Archive(archive_url))
    try:
        yield a, b, archive
    finally:
        attach(a.data_dir, None)
        attach(b.data_dir, None)
        a.close()
        b.close()


def test_ci_has_an_s3_server() -> None:
    """Where CI asks for S3 (``OCTSERVO_REQUIRE_S3=1``), moto and s3fs are installed."""
    from conftest import required

    why = s3_unavailable()
    if why is not None:
        if required("s3"):
            pytest.fail(f"CI needs moto and s3fs for the archive tests: {why}")
        pytest.skip(why)


def test_a_biopsy_is_published_and_another_rig_reads_it(rigs) -> None:
    a, b, archive = rigs
    biopsy, pts = _biopsy(a)
    folder = Path(biopsy.volume_path).parent.as_posix()
    manifest = archive.manifest(folder)
    assert manifest is not None
    assert "volume.ome.zarr/.zattrs" in manifest["files"]
    assert manifest["files"]["cloud.ply"]["size"] == (a.data_dir / biopsy.cloud_path).stat().st_size

    # Rig B has no copy: it fetches the folder, checks it and reads the same data.
    assert not (b.data_dir / biopsy.volume_path).exists()
    with b.session() as s:
        row = repo.get_biopsy(s, biopsy.id)
    vol = repo.open_biopsy_volume(row, b.data_dir)
    np.testing.assert_array_equal(vol.data, _volume().data)
    np.testing.assert_array_equal(repo.open_biopsy_cloud(row, b.data_dir).points_mm, pts)
    assert sha256_tree(b.data_dir / biopsy.volume_path) == biopsy.volume_sha256
    assert not (b.data_dir / folder / MANIFEST_NAME).exists()


def test_the_archived_zarr_opens_from_the_store_at_its_physical_scale(rigs) -> None:
    """What napari or ome-zarr do with the URL: zarr over fsspec, NGFF scale in µm."""
    a, _b, archive = rigs
    biopsy, _ = _biopsy(a)
    url = archive.url_of(biopsy.volume_path)
    options = {"endpoint_url": archive.fs.endpoint_url} if url.startswith("s3://") else {}
    group = zarr.open_group(url, mode="r", zarr_format=2, storage_options=options or None)
    ms = group.attrs["multiscales"][0]
    dx, dy, dz = VOXEL_UM
    assert ms["datasets"][0]["coordinateTransformations"][0] == {
        "type": "scale",
        "scale": [dz, dy, dx],
    }
    assert [ax["unit"] for ax in ms["axes"]] == ["micrometer"] * 3
    arr = group[ms["datasets"][0]["path"]]
    assert arr.shape == (20, 10, 12)
    np.testing.assert_array_equal(arr[:, 3, :], _volume().data[:, 3, :].T)


def test_a_changed_archived_file_is_refused(rigs) -> None:
    a, b, archive = rigs
    biopsy, _ = _biopsy(a)
    key = archive.key(biopsy.cloud_path)
    raw = bytearray(archive.fs.cat_file(key))
    raw[-1] ^= 0x01
    archive.fs.pipe_file(key, bytes(raw))
    with b.session() as s:
        row = repo.get_biopsy(s, biopsy.id)
    with pytest.raises(StoreIntegrityError, match="changed after it was published"):
        repo.open_biopsy_cloud(row, b.data_dir)
    assert not (b.data_dir / Path(biopsy.cloud_path).parent).exists()  # nothing half-fetched


def test_an_unpublished_folder_is_missing_not_half_read(rigs) -> None:
    """An upload cut before its manifest: the files are there, the folder does not count."""
    a, b, archive = rigs
    biopsy, _ = _biopsy(a)
    folder = Path(biopsy.volume_path).parent.as_posix()
    archive.fs.rm_file(archive.key(f"{folder}/{MANIFEST_NAME}"))
    with b.session() as s:
        row = repo.get_biopsy(s, biopsy.id)
    with pytest.raises(StoreIntegrityError, match="missing"):
        repo.open_biopsy_volume(row, b.data_dir)
    # The next start sweeps unreferenced, unpublished uploads once they are old enough.
    assert archive.sweep_unpublished("biopsies", referenced=[], grace_s=3600) == []
    assert archive.sweep_unpublished("biopsies", referenced=[folder.split("/")[1]], grace_s=0) == []
    assert archive.sweep_unpublished("biopsies", referenced=[], grace_s=-60) == [
        folder.split("/")[1]
    ]
    assert archive.folders("biopsies") == []


def test_a_failed_insert_and_a_delete_leave_nothing_in_the_archive(rigs) -> None:
    a, b, archive = rigs
    biopsy, _ = _biopsy(a)
    with a.session() as s:
        sample = repo.get_sample(s, biopsy.sample_id)
        s.expunge(sample)
        sample.id = 999  # the foreign key fails at insert time, after the upload
        with pytest.raises(sa.exc.IntegrityError):
            repo.create_biopsy(
                s, sample=sample, role="reference", volume=_volume(seed=5),
                cloud_points=np.zeros((3, 3)), T_oct_sample=np.eye(4), robot_q=np.zeros(6),
                quality={}, device_settings={}, acquired_by="op", data_dir=a.data_dir,
            )  # fmt: skip
    folder = Path(biopsy.volume_path).parent.name
    assert archive.folders("biopsies") == [folder]
    with b.session() as s:  # deleted through the other rig, which never fetched it
        repo.delete_biopsy(
            s, biopsy=repo.get_biopsy(s, biopsy.id), data_dir=b.data_dir, admin=True, actor="a"
        )
    assert archive.folders("biopsies") == []


def test_the_archive_probe_says_why_it_cannot_write(tmp_path: Path) -> None:
    ok = Archive((tmp_path / "fine").as_uri())
    assert ok.probe() is None
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        why = Archive(ro.as_uri() + "/sub").probe()
        # root ignores permissions: then the write simply succeeds
        assert why is None or "Permission" in why or "Errno" in why
    finally:
        ro.chmod(0o700)
    assert json.loads("{}") == {}
