"""A mesh file's declared counts are read, and refused when impossible, before any parser
allocates for them (server/devices/sim/mesh_limits.py): PLY headers (ASCII and binary), binary
and ASCII STL, OBJ line counts."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from server.devices.sim.mesh_limits import (
    MAX_VERTICES,
    MeshCounts,
    MeshLimitError,
    check_mesh_file,
    mesh_counts,
)
from server.devices.sim.samples import SampleMeshError, load_sample_mesh

TRIANGLE = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]


def ply_header(fmt: str, n_vertices: int, n_faces: int, *, extra: str = "") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\ncomment made by a test\nelement vertex {n_vertices}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\n{extra}end_header\n"
    ).encode()


def binary_ply(n_vertices: int = 3, n_faces: int = 1, *, declared: int | None = None) -> bytes:
    body = b"".join(struct.pack("<3f", *TRIANGLE[i % 3]) for i in range(n_vertices))
    body += b"".join(struct.pack("<B3i", 3, 0, 1, 2) for _ in range(n_faces))
    v = n_vertices if declared is None else declared
    return ply_header("binary_little_endian", v, n_faces) + body


def ascii_ply(*, declared: int = 3) -> bytes:
    return ply_header("ascii", declared, 1) + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"


def binary_stl(n: int, *, declared: int | None = None) -> bytes:
    tri = struct.pack("<12fH", 0, 0, 1, *(c for v in TRIANGLE for c in v), 0)
    count = n if declared is None else declared
    return b"\0" * 80 + struct.pack("<I", count) + tri * n


def test_honest_files_give_their_counts() -> None:
    assert mesh_counts(binary_ply(), suffix=".ply") == MeshCounts(3, 1)
    assert mesh_counts(ascii_ply(), suffix=".ply") == MeshCounts(3, 1)
    assert mesh_counts(binary_stl(4), suffix=".stl") == MeshCounts(12, 4)
    ascii_stl = b"solid t\n" + b"facet normal 0 0 1\nouter loop\nendloop\nendfacet\n" * 2
    assert mesh_counts(ascii_stl, suffix=".STL") == MeshCounts(6, 2)
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n  v 1 1 0\nvn 0 0 1\nf 1 2 3\nf 1 2 3 4\n"
    assert mesh_counts(obj, suffix=".obj") == MeshCounts(4, 1 + 2)  # a quad: 2 triangles


@pytest.mark.parametrize("declared", [40_000_000, 2_000_000_000, 10**30])
def test_the_ply_bomb_is_refused_from_its_header(declared: int) -> None:
    """The issue's 283-byte file: an ASCII PLY whose header declares 40 million vertices."""
    data = ascii_ply(declared=declared)
    assert len(data) < 300
    with pytest.raises(MeshLimitError, match=rf"declares {declared} vertex .* impossible"):
        mesh_counts(data, suffix=".ply")
    with pytest.raises(MeshLimitError, match=f"{declared} vertex"):
        mesh_counts(binary_ply(declared=declared), suffix=".ply")


def test_binary_counts_must_fit_the_bytes_exactly_enough() -> None:
    # 3 vertices of 12 bytes and one face of 13 fit; a 4th vertex does not.
    mesh_counts(binary_ply(), suffix=".ply")
    with pytest.raises(MeshLimitError, match="4 vertex elements \\(12 bytes each\\)"):
        mesh_counts(binary_ply(declared=4)[:-13], suffix=".ply")
    faces = ply_header("binary_big_endian", 0, 1000)
    with pytest.raises(MeshLimitError, match="1000 face elements \\(1 bytes each\\)"):
        mesh_counts(faces + b"\0" * 999, suffix=".ply")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex 3\n", "no 'end_header'"),
        (b"plx\nformat ascii 1.0\nend_header\n", "starts with the line 'ply'"),
        (b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "not a whole number"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty half x\nend_header\n", "unknown"),
        (b"ply\nformat zip 1.0\nend_header\n", "unknown PLY format"),
        (b"ply\nformat ascii 1.0\nhello\nend_header\n", "line 3 is not PLY"),
        (b"ply\nformat ascii 1.0\n" + b"comment x\n" * 10_000 + b"end_header\n", "first 65536"),
    ],
)
def test_malformed_ply_headers_say_what_is_wrong(data: bytes, message: str) -> None:
    with pytest.raises(MeshLimitError, match=message):
        mesh_counts(data, suffix=".ply")


def test_a_binary_stl_count_beyond_its_size_is_refused() -> None:
    with pytest.raises(MeshLimitError, match=r"declares 40000000 triangles .* 84 bytes"):
        mesh_counts(binary_stl(0, declared=40_000_000), suffix=".stl")
    with pytest.raises(MeshLimitError, match="at least 84 bytes"):
        mesh_counts(b"\0" * 10, suffix=".stl")


def test_the_limits_are_enforced_on_honest_counts(tmp_path: Path) -> None:
    path = tmp_path / "many.obj"
    path.write_bytes(b"v 0 0 0\n" * 11 + b"f 1 2 3 4 5 6\n")
    assert check_mesh_file(path) == MeshCounts(11, 4)
    with pytest.raises(MeshLimitError, match="11 vertices; the limit is 10"):
        check_mesh_file(path, max_vertices=10)
    with pytest.raises(MeshLimitError, match=r"4 triangles .* the limit is 3"):
        check_mesh_file(path, max_triangles=3)
    assert MAX_VERTICES >= 100_000  # a real sample mesh fits


def test_load_sample_mesh_checks_before_open3d(tmp_path: Path) -> None:
    path = tmp_path / "bomb.ply"
    path.write_bytes(ascii_ply(declared=2_000_000_000))
    with pytest.raises(SampleMeshError, match=r"bomb\.ply: .*2000000000 vertex"):
        load_sample_mesh(path, name="bomb")
