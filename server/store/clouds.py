"""Segmented point clouds as binary little-endian PLY (mm, oct frame).

Header and records are written directly from a numpy structured array: no Open3D needed, and
coordinates are stored as ``double`` so a cloud reads back bit for bit. Open3D, MeshLab,
CloudCompare and Blender read these files.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from server.core.files import atomic_write_bytes

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
                 "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip
_MAX_HEADER = 64 * 1024


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """A cloud as stored: points and optional per-point attributes."""

    points_mm: npt.NDArray[np.float64]
    """(n, 3) positions, mm, oct frame."""
    intensity: npt.NDArray[np.float32] | None = None
    """(n,) OCT intensity of each point, if stored."""
    colors: npt.NDArray[np.uint8] | None = None
    """(n, 3) RGB, if stored."""
    comments: tuple[str, ...] = ()
    """The header's comment lines."""

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])


def encode_ply(
    points_mm: npt.ArrayLike,
    *,
    intensity: npt.ArrayLike | None = None,
    colors: npt.ArrayLike | None = None,
    comments: tuple[str, ...] = ("octservo segmented cloud", "units mm, frame oct"),
) -> bytes:
    """The binary little-endian PLY bytes of a cloud."""
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), not {pts.shape}")
    n = pts.shape[0]
    fields: list[tuple[str, str]] = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if intensity is not None:
        fields.append(("intensity", "<f4"))
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(n, dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        inten = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if inten.shape != (n,):
            raise ValueError(f"intensity must have {n} values, not {inten.shape[0]}")
        rec["intensity"] = inten
    if colors is not None:
        rgb = np.asarray(colors)
        if rgb.shape != (n, 3):
            raise ValueError(f"colors must be ({n}, 3), not {rgb.shape}")
        rgb = np.asarray(rgb, dtype=np.uint8)
        rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    lines = ["ply", "format binary_little_endian 1.0"]
    for c in comments:
        if "\n" in c or "\r" in c:
            raise ValueError("a PLY comment is one line")
        lines.append(f"comment {c}")
    lines.append(f"element vertex {n}")
    for name, code in fields:
        lines.append(f"property {_NUMPY_TO_PLY[np.dtype(code).str[1:]]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    return header + rec.tobytes()


def write_ply(
    path: Path,
    points_mm: npt.ArrayLike,
    *,
    intensity: npt.ArrayLike | None = None,
    colors: npt.ArrayLike | None = None,
) -> str:
    """Write a cloud as binary PLY at ``path`` (atomically; never overwrites). Returns SHA-256."""
    return atomic_write_bytes(Path(path), encode_ply(points_mm, intensity=intensity, colors=colors))


def _parse_header(buf: bytes) -> tuple[str, int, list[tuple[str, str]], list[str], int]:
    end = buf.find(b"end_header")
    if not buf.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (no 'ply' magic or no 'end_header')")
    body_start = buf.index(b"\n", end) + 1
    fmt, n, props, comments = "", -1, [], []
    element: str | None = None
    for raw in buf[:end].decode("ascii").splitlines()[1:]:
        words = raw.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] in ("comment", "obj_info"):
            comments.append(raw.split(None, 1)[1] if len(words) > 1 else "")
        elif words[0] == "element":
            if element is not None:
                raise ValueError(f"only a single 'vertex' element is supported, found {words[1]}")
            element, n = words[1], int(words[2])
            if element != "vertex":
                raise ValueError(f"expected a 'vertex' element, found {element!r}")
        elif words[0] == "property":
            if words[1] == "list":
                raise ValueError("list properties (faces) are not supported in a point cloud")
            if words[1] not in _PLY_TYPES:
                raise ValueError(f"unknown PLY property type {words[1]!r}")
            props.append((words[2], _PLY_TYPES[words[1]]))
    if n < 0:
        raise ValueError("PLY header has no vertex element")
    return fmt, n, props, comments, body_start


def decode_ply(buf: bytes) -> PointCloud:
    """Parse binary PLY bytes (little- or big-endian; a single vertex element)."""
    fmt, n, props, comments, start = _parse_header(buf[:_MAX_HEADER])
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if endian is None:
        raise ValueError(f"only binary PLY is supported, not {fmt!r}")
    dtype = np.dtype([(name, endian + code) for name, code in props])
    need = n * dtype.itemsize
    if len(buf) - start < need:
        raise ValueError(f"PLY truncated: {len(buf) - start} bytes of data, {need} expected")
    rec = np.frombuffer(buf, dtype=dtype, count=n, offset=start)
    names = set(dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise ValueError("PLY vertices have no x, y, z")
    pts = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float64)
    intensity = rec["intensity"].astype(np.float32) if "intensity" in names else None
    colors = None
    if {"red", "green", "blue"} <= names:
        colors = np.column_stack([rec["red"], rec["green"], rec["blue"]]).astype(np.uint8)
    return PointCloud(points_mm=pts, intensity=intensity, colors=colors, comments=tuple(comments))


def read_ply(path: Path) -> PointCloud:
    """Read a binary PLY cloud."""
    return decode_ply(Path(path).read_bytes())


def ply_header(path: Path) -> dict[str, Any]:
    """Format, vertex count, properties and comments of a PLY file, without its data."""
    with open(path, "rb") as f:
        fmt, n, props, comments, _ = _parse_header(f.read(_MAX_HEADER))
    return {"format": fmt, "n_points": n, "properties": [p for p, _ in props], "comments": comments}
