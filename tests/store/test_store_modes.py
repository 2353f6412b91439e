"""What the store creates is its service user's alone: every file under the data dir 0600,
every directory 0700, whatever the umask of the process that writes them (issue 22): the
database and its -wal/-shm, the biopsies' OME-Zarr folders and PLY clouds, the meshes, the
pending job ends, the disk reserve, the admin token."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
from kits.api_testkit import make_settings, prepare_reference, register_and_acquire, running_app
from kits.served import served

from server.api.app import ADMIN_TOKEN_FILE
from server.store.db import DB_FILENAME
from server.store.pending import PENDING_DIR, save_pending_end
from server.store.space import RESERVE_NAME

#: A tiny valid ASCII PLY mesh (one tetrahedron, mm) for an upload.
TETRAHEDRON_PLY = b"""ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
element face 4
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
0 1 0
0 0 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""


def modes(data_dir: Path) -> dict[str, str]:
    """Every path under ``data_dir`` (not itself) that is not private, with its mode."""
    loose: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(data_dir):
        for name in (*dirnames, *filenames):
            path = Path(dirpath, name)
            st = path.lstat()
            want = 0o700 if stat.S_ISDIR(st.st_mode) else 0o600
            if stat.S_IMODE(st.st_mode) != want:
                loose[str(path.relative_to(data_dir))] = oct(stat.S_IMODE(st.st_mode))
    return loose


def _names(data_dir: Path) -> set[str]:
    return {p.name for p in data_dir.rglob("*")}


@pytest.fixture
def permissive_umask() -> Iterator[None]:
    """umask 0 in this process: only the store's own modes stand between the files and
    everyone (the umask is process-wide: the app's threads write under it too)."""
    old = os.umask(0)
    try:
        yield
    finally:
        os.umask(old)


def test_the_store_writes_private_files_whatever_the_umask(
    tmp_path: Path, permissive_umask: None
) -> None:
    data_dir = tmp_path / "data"
    with running_app(make_settings(data_dir)) as api:
        register_and_acquire(api)
        files = {"file": ("tetra.ply", TETRAHEDRON_PLY, "application/octet-stream")}
        r = api.post("/api/v1/sim/meshes", role="operator", files=files, data={"name": "tetra"})
        assert r.status_code == 201, r.text
        save_pending_end(data_dir, 99, {"state": "stopped"})
        loose_while_running = modes(data_dir)  # the -wal and -shm exist now
        names = _names(data_dir)
    for expected in (
        DB_FILENAME,
        f"{DB_FILENAME}-wal",
        f"{DB_FILENAME}-shm",
        RESERVE_NAME,
        "meshes",
        PENDING_DIR,
        "cloud.ply",
        ".zattrs",
    ):
        assert expected in names, sorted(names)
    assert loose_while_running == {}
    assert modes(data_dir) == {}


@pytest.mark.faults
def test_served_with_a_permissive_umask_keeps_the_data_dir_private(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    with served(data_dir, issue_tokens=False, umask=0o022) as srv:
        # The server made the database (and the admin token) itself.
        srv.tokens["operator"] = (data_dir / ADMIN_TOKEN_FILE).read_text().strip()
        prepare_reference(srv)
        with srv.client("operator") as c:
            files = {"file": ("tetra.ply", TETRAHEDRON_PLY, "application/octet-stream")}
            r = c.post("/api/v1/sim/meshes", files=files, data={"name": "tetra"})
            assert r.status_code == 201, r.text
        loose_while_running = modes(data_dir)  # the -wal and -shm exist now
        names = _names(data_dir)
    assert {DB_FILENAME, f"{DB_FILENAME}-wal", f"{DB_FILENAME}-shm", "cloud.ply"} <= names
    assert loose_while_running == {}
    assert modes(data_dir) == {}
