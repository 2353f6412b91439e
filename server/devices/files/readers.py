"""Read a recorded C-scan from a file, whatever its format, as a ``Volume`` in octservo's
layout: ``data`` shape (nx, ny, nz) — x the fast scan axis, y the slow one, z depth —,
voxel pitch in µm, log-scaled uint8 (or uint16) counts.

Formats (``read_volume`` dispatches on the path):

- ``.oct``: Thorlabs ThorImage OCT (a zip with ``Header.xml`` and float32 dB intensities;
  layout and the dB → counts window in ``octfile``).
- ``.npy`` with a ``<stem>.json`` sidecar ``{"voxel_size_um": [x, y, z]}`` (optional
  ``"acquired_at"`` ISO time, ``"acquisition_s"``, ``"metadata"``): the array is (nx, ny, nz).
- ``.nrrd``/``.nhdr`` (pynrrd, the ``files`` extra): axes in file order (fastest first) are
  x, y, z; spacings from ``space directions`` (axis-aligned only) or ``spacings``, in
  ``space units`` (mm when absent, the NRRD/3D Slicer convention; µm accepted).
- an OME-Zarr folder written by octservo's store (``server.devices.files.omezarr``).

uint8/uint16 arrays are taken as counts; float arrays (npy, NRRD) as dB through the same
window as ``.oct`` files. Every failure is a ``DeviceError`` that names the file, says what
is wrong and what to do.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from server.devices.files import omezarr as zarr_store
from server.devices.files.octfile import (
    DEFAULT_DB_WINDOW,
    counts_to_db,
    db_to_counts,
    read_oct_file,
    write_oct_file,
)
from server.devices.interfaces import DeviceError, Volume

__all__ = [
    "DEFAULT_DB_WINDOW",
    "SUFFIXES",
    "counts_to_db",
    "db_to_counts",
    "is_volume_path",
    "read_volume",
    "write_oct_file",
]

#: File suffixes ``read_volume`` knows (OME-Zarr is a folder, recognised by its contents).
SUFFIXES = (".oct", ".npy", ".nrrd", ".nhdr")
_UM_PER_UNIT = {"mm": 1000.0, "millimeter": 1000.0, "um": 1.0, "µm": 1.0, "micron": 1.0}
_UM_PER_UNIT |= {"microns": 1.0, "micrometer": 1.0, "micrometers": 1.0}


def _is_zarr(path: Path) -> bool:
    return path.is_dir() and any((path / n).is_file() for n in (".zattrs", ".zgroup", "zarr.json"))


def is_volume_path(path: Path) -> bool:
    """True when ``read_volume`` would try ``path`` (by suffix, or an OME-Zarr folder)."""
    path = Path(path)
    return _is_zarr(path) or (path.is_file() and path.suffix.lower() in SUFFIXES)


def read_volume(
    path: Path,
    *,
    db_window: tuple[float, float] | None = None,
    dtype: npt.DTypeLike | None = None,
) -> Volume:
    """Read the C-scan at ``path`` (see the module docstring for the formats).

    ``db_window``/``dtype``: how dB floats become counts (None: what the file recorded, else
    0–70 dB to uint8); ignored for files that already hold counts."""
    path = Path(path)
    if not path.exists():
        raise DeviceError(f"{path.name}: no such file or folder; check the path")
    if path.is_dir():
        if _is_zarr(path):
            return _read_zarr(path)
        raise DeviceError(
            f"{path.name} is a folder but not an OME-Zarr volume; give a volume file "
            f"({', '.join(SUFFIXES)}) or a folder written by octservo's store"
        )
    suffix = path.suffix.lower()
    if suffix == ".oct":
        return read_oct_file(path, db_window=db_window, dtype=dtype)
    if suffix == ".npy":
        return _read_npy(path, db_window=db_window, dtype=dtype)
    if suffix in (".nrrd", ".nhdr"):
        return _read_nrrd(path, db_window=db_window, dtype=dtype)
    raise DeviceError(
        f"{path.name}: unknown volume format {suffix or '(no suffix)'}; octservo reads "
        f"{', '.join(SUFFIXES)} files and OME-Zarr folders"
    )


def _as_counts(
    path: Path,
    array: npt.NDArray[Any],
    *,
    db_window: tuple[float, float] | None,
    dtype: npt.DTypeLike | None,
) -> npt.NDArray[np.uint8] | npt.NDArray[np.uint16]:
    if array.ndim != 3 or min(array.shape) < 1:
        raise DeviceError(f"{path.name}: a C-scan is a 3D array (nx, ny, nz), not {array.shape}")
    if array.dtype in (np.uint8, np.uint16):
        return np.ascontiguousarray(array)
    if array.dtype.kind == "f":
        if not np.isfinite(array).all():
            raise DeviceError(f"{path.name}: the volume holds NaN or infinite values; fix it")
        return db_to_counts(array, window=db_window or DEFAULT_DB_WINDOW, dtype=dtype or np.uint8)
    raise DeviceError(
        f"{path.name}: {array.dtype} voxels; store uint8/uint16 log-scaled counts, or float dB"
    )


def _voxel_size(path: Path, value: Any, where: str) -> tuple[float, float, float]:
    try:
        sizes = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        sizes = ()
    if len(sizes) != 3 or not all(math.isfinite(s) and s > 0 for s in sizes):
        raise DeviceError(
            f"{path.name}: {where} must be three positive voxel pitches in µm [x, y, z], "
            f"got {value!r}"
        )
    return sizes


def _mtime(path: Path) -> dt.datetime:
    return dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC)


def _read_npy(
    path: Path, *, db_window: tuple[float, float] | None, dtype: npt.DTypeLike | None
) -> Volume:
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        raise DeviceError(
            f"{path.name}: no voxel size; write {sidecar.name} beside it with "
            '{"voxel_size_um": [x, y, z]}'
        )
    try:
        side = json.loads(sidecar.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeviceError(f"{sidecar.name}: not valid JSON ({exc}); fix the sidecar") from None
    if not isinstance(side, dict):
        raise DeviceError(f'{sidecar.name}: expected an object {{"voxel_size_um": [x, y, z]}}')
    voxel = _voxel_size(path, side.get("voxel_size_um"), f"{sidecar.name} voxel_size_um")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise DeviceError(f"{path.name}: not a readable .npy array ({exc}); re-save it") from None
    meta = dict(side.get("metadata") or {})
    if isinstance(side.get("acquisition_s"), int | float):
        meta["acquisition_s"] = float(side["acquisition_s"])
    meta.update(source_file=path.name, source_format="npy")
    acquired = side.get("acquired_at")
    return Volume(
        data=_as_counts(path, array, db_window=db_window, dtype=dtype),
        voxel_size_um=voxel,
        acquired_at=dt.datetime.fromisoformat(acquired) if acquired else _mtime(path),
        metadata=meta,
    )


def _nrrd_spacing_um(path: Path, header: dict[str, Any]) -> tuple[float, float, float]:
    units = header.get("space units")
    scale = [1000.0] * 3  # NRRD's (and 3D Slicer's) convention: mm
    if units is not None:
        try:
            scale = [_UM_PER_UNIT[str(u).strip().lower()] for u in units]
        except KeyError:
            raise DeviceError(f"{path.name}: space units {list(units)}; use mm or µm") from None
    directions = header.get("space directions")
    if directions is not None:
        d = np.asarray(directions, dtype=np.float64)
        if d.shape != (3, 3) or not np.isfinite(d).all():
            raise DeviceError(f"{path.name}: space directions {d.tolist()} are not 3 spatial axes")
        if np.abs(d - np.diag(np.diag(d))).max() > 1e-9 * np.abs(d).max():
            raise DeviceError(
                f"{path.name}: the volume is rotated (non-diagonal space directions); octservo "
                "reads axis-aligned grids: resample it onto x, y, z first"
            )
        pitch = np.abs(np.diag(d))
    elif header.get("spacings") is not None:
        pitch = np.asarray(header["spacings"], dtype=np.float64)
    else:
        raise DeviceError(f"{path.name}: no spacings or space directions; add the voxel pitch")
    return _voxel_size(path, pitch * np.asarray(scale), "the NRRD voxel pitch")


def _read_nrrd(
    path: Path, *, db_window: tuple[float, float] | None, dtype: npt.DTypeLike | None
) -> Volume:
    try:
        import nrrd  # lazily: the optional "files" extra
    except ImportError:
        raise DeviceError(
            f"{path.name}: reading NRRD needs pynrrd; install it with pip install -e '.[files]'"
        ) from None
    try:
        array, header = nrrd.read(str(path))
    except (OSError, ValueError, nrrd.NRRDError) as exc:
        raise DeviceError(f"{path.name}: not a readable NRRD file ({exc}); re-export it") from None
    data = _as_counts(path, np.asarray(array), db_window=db_window, dtype=dtype)
    return Volume(
        data=data,
        voxel_size_um=_nrrd_spacing_um(path, header),
        acquired_at=_mtime(path),
        metadata={"source_file": path.name, "source_format": "nrrd"},
    )


def _read_zarr(path: Path) -> Volume:
    try:
        volume = zarr_store.read_volume(path)
    except Exception as exc:  # zarr raises many kinds; a damaged store is the user's problem
        raise DeviceError(
            f"{path.name}: not a readable octservo OME-Zarr volume ({exc}); re-export it"
        ) from None
    meta = {**volume.metadata, "source_file": path.name, "source_format": "ome-zarr"}
    return Volume(volume.data, volume.voxel_size_um, volume.acquired_at, meta)
