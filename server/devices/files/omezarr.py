"""C-scans as OME-Zarr (NGFF 0.4, Zarr format 2), the layout napari and Fiji read at scale.

Axis order: NGFF wants the spatial axes ordered z, y, x, so the array is stored transposed to
``(nz, ny, nx)`` with ``scale = [dz, dy, dx]`` µm — z (depth), y (slow scan), x (fast scan) of
the ``oct`` frame. A ``translation`` of half a voxel puts each voxel's centre where the oct
frame has it (voxel (i, j, k) spans [i, i+1) x pitch from the first voxel corner), so a
viewer's world coordinates are oct-frame µm. ``read_volume`` returns the octservo layout
``(nx, ny, nz)`` again; the convention is also written into the attributes under
``"octservo"`` with the acquisition time, voxel size and device metadata.

Compression: Blosc-Zstd level 1 (byte shuffle, a no-op for uint8 and a gain for uint16):
speckle leaves OCT little redundancy, and level 1 is several times faster than level 3 for
a ratio as good. Blosc is the codec every OME-Zarr reader supports.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr
from numcodecs import Blosc

from server.core.files import atomic_write_dir, sha256_tree
from server.core.jsonable import to_jsonable
from server.devices.interfaces import Volume

NGFF_VERSION = "0.4"
#: Version of our own ``"octservo"`` attribute block.
FORMAT_VERSION = 1
#: The array inside the OME-Zarr group (single resolution level).
DATASET_PATH = "0"
AXIS_CONVENTION = (
    "array axes (z, y, x) = octservo oct frame (depth, slow scan, fast scan); "
    "octservo Volume.data is the transpose, shape (nx, ny, nz)"
)
_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))


def default_chunks(shape_zyx: tuple[int, int, int]) -> tuple[int, int, int]:
    """Chunks of at most 256 x 128 x 128 (z, y, x): 4 MB of uint8, whole B-scan tiles."""
    nz, ny, nx = shape_zyx
    return min(nz, 256), min(ny, 128), min(nx, 128)


def _swap_xz(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """``a.transpose(2, 1, 0)`` as a C-contiguous copy, one 2D transpose per index of axis 1:
    numpy's 3D strided copy of a uint8 volume is ten times slower (2.9 s vs 0.2 s at full
    size), and zarr would do that gather chunk by chunk."""
    out = np.empty(a.shape[::-1], dtype=a.dtype)
    for j in range(a.shape[1]):
        out[:, j, :] = a[:, j, :].T
    return out


def _compressor() -> Blosc:
    return Blosc(cname="zstd", clevel=1, shuffle=Blosc.SHUFFLE)


def ngff_attrs(volume: Volume, *, name: str = "oct") -> dict[str, Any]:
    """The group attributes (``.zattrs``) for ``volume``."""
    dx, dy, dz = (float(v) for v in volume.voxel_size_um)
    axes = [{"name": a, "type": "space", "unit": "micrometer"} for a in ("z", "y", "x")]
    hi = int(np.iinfo(volume.data.dtype).max)
    return {
        "multiscales": [
            {
                "version": NGFF_VERSION,
                "name": name,
                "axes": axes,
                "datasets": [
                    {
                        "path": DATASET_PATH,
                        "coordinateTransformations": [
                            {"type": "scale", "scale": [dz, dy, dx]},
                            {"type": "translation", "translation": [dz / 2, dy / 2, dx / 2]},
                        ],
                    }
                ],
            }
        ],
        "omero": {
            "version": NGFF_VERSION,
            "name": name,
            "channels": [
                {
                    "label": "OCT (log intensity)",
                    "color": "FFFFFF",
                    "active": True,
                    "window": {"min": 0, "max": hi, "start": 0, "end": hi},
                }
            ],
            "rdefs": {"model": "greyscale"},
        },
        "octservo": {
            "format_version": FORMAT_VERSION,
            "axis_convention": AXIS_CONVENTION,
            "shape_xyz": list(volume.shape),
            "voxel_size_um": [dx, dy, dz],
            "acquired_at": volume.acquired_at.isoformat(),
            "metadata": to_jsonable(volume.metadata),
        },
    }


def write_volume(path: Path, volume: Volume, *, chunks: tuple[int, int, int] | None = None) -> str:
    """Write ``volume`` as an OME-Zarr directory at ``path`` (atomically; never overwrites).

    ``chunks`` is in the stored (z, y, x) order. Returns the tree's SHA-256
    (``files.sha256_tree``)."""
    data = np.asarray(volume.data)
    if data.dtype not in _DTYPES or data.ndim != 3:
        raise ValueError(f"a C-scan is a 3D uint8/uint16 array, not {data.dtype} {data.shape}")
    if volume.acquired_at.tzinfo is None:
        raise ValueError("Volume.acquired_at must be timezone-aware (UTC)")
    nx, ny, nz = data.shape
    chunks = chunks or default_chunks((nz, ny, nx))
    attrs = ngff_attrs(volume)
    with atomic_write_dir(path) as tmp:
        group = zarr.open_group(tmp, mode="w", zarr_format=2)
        group.attrs.update(attrs)
        arr = group.create_array(
            DATASET_PATH,
            shape=(nz, ny, nx),
            dtype=data.dtype,
            chunks=chunks,
            compressors=_compressor(),
            fill_value=0,
            # NGFF (since 0.2) allows only "/" between chunk indices.
            chunk_key_encoding={"name": "v2", "separator": "/"},
        )
        # One slab of chunk rows along y at a time: bounded memory, whole chunks per write.
        for j0 in range(0, ny, chunks[1]):
            j1 = min(j0 + chunks[1], ny)
            arr[:, j0:j1, :] = _swap_xz(data[:, j0:j1, :])
    return sha256_tree(path)


def read_attrs(path: Path) -> dict[str, Any]:
    """The OME-Zarr group attributes, read as plain JSON."""
    return json.loads((Path(path) / ".zattrs").read_text(encoding="utf-8"))


def read_volume(path: Path) -> Volume:
    """Read an OME-Zarr written by ``write_volume``; data back in (nx, ny, nz) order, C-order."""
    path = Path(path)
    group = zarr.open_group(path, mode="r", zarr_format=2)
    attrs = dict(group.attrs)
    ours = attrs.get("octservo")
    if not isinstance(ours, dict) or ours.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} is not an octservo OME-Zarr (format {FORMAT_VERSION})")
    arr = group[DATASET_PATH]
    if not isinstance(arr, zarr.Array):
        raise ValueError(f"{path}: {DATASET_PATH} is a group, not the volume's array")
    nz, ny, nx = arr.shape
    if [nx, ny, nz] != list(ours["shape_xyz"]):
        raise ValueError(f"{path}: array shape {arr.shape} != recorded {ours['shape_xyz']} (xyz)")
    data = np.empty((nx, ny, nz), dtype=arr.dtype)
    step = arr.chunks[1]
    for j0 in range(0, ny, step):
        j1 = min(j0 + step, ny)
        data[:, j0:j1, :] = _swap_xz(np.asarray(arr[:, j0:j1, :]))
    dx, dy, dz = (float(v) for v in ours["voxel_size_um"])
    return Volume(
        data=data,
        voxel_size_um=(dx, dy, dz),
        acquired_at=dt.datetime.fromisoformat(ours["acquired_at"]),
        metadata=dict(ours.get("metadata") or {}),
    )
