"""Thorlabs ThorImage OCT ``.oct`` files: read one as a ``Volume``, write one in the same layout.

An ``.oct`` file is a zip archive. ``Header.xml`` (root ``<Ocity>``) lists the data files in
``<DataFiles>``; the processed volume is the ``<DataFile Type="Real" BytesPerPixel="4"
SizeZ=… SizeX=… SizeY=… RangeZ=… RangeX=… RangeY=…>data\\Intensity.data</DataFile>`` entry
(ranges in mm), and ``<Image>`` repeats the grid as ``<SizePixel>``, ``<SizeReal Unit="mm">``
and ``<PixelSpacing>`` with ``<AxisOrder>ZXYT</AxisOrder>``. ``data/Intensity.data`` holds
little-endian float32 intensities in dB, depth fastest: sample (z, x, y) sits at index
``(y·SizeX + x)·SizeZ + z`` — each A-scan contiguous, B-scans (x) one after another along the
slow axis y. Spacings are range / size (pixel pitch, the octservo convention too). This
layout is what the public Python and MATLAB readers of ThorImage files read; the reader takes
sizes from the DataFile attributes and spacings from ``PixelSpacing``, else from the ranges.

dB → counts (our pipeline's log-scaled uint8/uint16): a linear window ``(lo_db, hi_db)``
mapped onto 0..max of the dtype, ``count = round(clip((dB - lo) / (hi - lo), 0, 1) · max)``.
The default window is 0–70 dB, the display range Thorlabs' SDK recommends for its intensity.
It is invertible on the count grid: ``dB = lo + count · (hi - lo) / max`` (what
``write_oct_file`` stores) reads back to the same count exactly, so a recorded volume
replays bit for bit. Files we write also carry an ``octservo.json`` member (window, dtype,
acquisition time and device metadata), which Thorlabs' tools ignore; a ThorImage file
without it is read with the window given (default 0–70 dB): choose one that puts the
device's noise floor near count 36, where the simulator puts its own (10 dB above count 0 at
3.64 counts/dB), since the segmentation defaults were tuned on it.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np
import numpy.typing as npt

from server.core.files import atomic_writer
from server.core.jsonable import to_jsonable
from server.devices.interfaces import DeviceError, Volume

#: dB mapped to count 0 and to the dtype's largest count.
DEFAULT_DB_WINDOW: tuple[float, float] = (0.0, 70.0)
HEADER_NAME = "Header.xml"
INTENSITY_NAME = "data/Intensity.data"
OCTSERVO_NAME = "octservo.json"
FORMAT_VERSION = 1
_COUNT_DTYPES: dict[str, np.dtype[np.unsignedinteger]] = {
    "uint8": np.dtype(np.uint8),
    "uint16": np.dtype(np.uint16),
}
_F32 = np.dtype("<f4")
_MAX_SIZE = 1 << 16  # per axis: far beyond any scanner, small enough to refuse nonsense early
_AXES = ("X", "Y", "Z")


def _fail(path: Path, what: str, todo: str) -> DeviceError:
    return DeviceError(f"{path.name}: {what}; {todo}")


def _count_dtype(dtype: npt.DTypeLike | None) -> np.dtype:
    d = np.dtype(np.uint8 if dtype is None else dtype)
    if d not in _COUNT_DTYPES.values():
        raise ValueError(f"volumes are uint8 or uint16 counts, not {d}")
    return d


def _check_window(window: Sequence[float]) -> tuple[float, float]:
    lo, hi = (float(w) for w in window)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"a dB window is (lo, hi) with lo < hi, got {window}")
    return lo, hi


def db_to_counts(
    db: npt.NDArray[np.floating],
    *,
    window: tuple[float, float] = DEFAULT_DB_WINDOW,
    dtype: npt.DTypeLike = np.uint8,
) -> npt.NDArray[np.uint8] | npt.NDArray[np.uint16]:
    """Map dB onto counts through ``window`` (see the module docstring); same shape."""
    lo, hi = _check_window(window)
    d = _count_dtype(dtype)
    top = float(np.iinfo(d).max)
    scale = np.float32(top / (hi - lo))
    offset = np.float32(0.5 - lo * top / (hi - lo))  # +0.5: round, not floor
    a = np.asarray(db)
    out = np.empty(a.shape, dtype=d)
    # A volume one slice of its first axis at a time, in float32: bounded temporaries.
    pairs = zip(a, out, strict=True) if a.ndim >= 3 else [(a, out)]
    for src, dst in pairs:
        y = np.multiply(src, scale, dtype=np.float32)
        y += offset
        np.clip(y, 0.0, top, out=y)
        np.copyto(dst, y, casting="unsafe")
    return out


def counts_to_db(
    counts: npt.NDArray[np.integer],
    *,
    window: tuple[float, float] = DEFAULT_DB_WINDOW,
) -> npt.NDArray[np.float32]:
    """The inverse of ``db_to_counts`` on the count grid: float32 dB."""
    lo, hi = _check_window(window)
    c = np.asarray(counts)
    top = int(np.iinfo(c.dtype).max)
    table = (np.arange(top + 1, dtype=np.float64) * ((hi - lo) / top) + lo).astype(_F32)
    return table[c]  # a lookup: exact, and faster than the arithmetic


# --- reading ----------------------------------------------------------------------------------


def _member(zf: zipfile.ZipFile, name: str) -> zipfile.ZipInfo | None:
    """A member by name, whatever the separator (ThorImage wrote ``data\\…`` on Windows) or
    case."""
    want = name.replace("\\", "/").lower()
    found = [i for i in zf.infolist() if i.filename.replace("\\", "/").lower() == want]
    return found[0] if len(found) == 1 else None


def _float(text: str | None) -> float | None:
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def _parse_header(path: Path, raw: bytes) -> dict[str, Any]:
    if b"<!DOCTYPE" in raw or b"<!ENTITY" in raw:
        raise _fail(path, "Header.xml declares a DOCTYPE/ENTITY", "ThorImage never does: re-export")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise _fail(path, f"Header.xml is not valid XML ({exc})", "re-export the file") from None
    if root.tag != "Ocity":
        raise _fail(
            path, f"Header.xml has root <{root.tag}>, not <Ocity>", "is it a ThorImage file?"
        )
    entry = None
    for df in root.iter("DataFile"):
        if (df.text or "").replace("\\", "/").strip().lower().endswith("intensity.data"):
            entry = df
    if entry is None:
        raise _fail(
            path,
            "no processed intensity (data\\Intensity.data) in it, only raw spectra",
            "save it with processed data in ThorImage OCT (Settings → Storage format)",
        )
    if entry.get("Type", "Real") != "Real" or entry.get("BytesPerPixel", "4") != "4":
        raise _fail(
            path,
            f"Intensity.data is {entry.get('Type')} with {entry.get('BytesPerPixel')} bytes a "
            "pixel, not Real float32",
            "export the intensity in dB (ThorImage's default)",
        )
    order = root.findtext("Image/AxisOrder")
    if order is not None and not order.strip().upper().startswith("ZXY"):
        raise _fail(path, f"axis order {order.strip()}, not ZXYT", "export it in the default order")
    sizes: dict[str, int] = {}
    for a in _AXES:
        try:
            sizes[a] = int(entry.get(f"Size{a}", "1"))
        except ValueError:
            raise _fail(path, f"Size{a}={entry.get(f'Size{a}')!r}", "re-export it") from None
        if not 1 <= sizes[a] <= _MAX_SIZE:
            raise _fail(path, f"Size{a}={sizes[a]} is out of range", "re-export it")
    if sizes["Y"] == 1:
        raise _fail(path, "it holds one B-scan, not a volume", "acquire a 3D (C-scan) dataset")
    spacing_mm: dict[str, float] = {}
    for a in _AXES:
        pitch = _float(root.findtext(f"Image/PixelSpacing/Size{a}"))
        if pitch is None:
            rng = _float(entry.get(f"Range{a}")) or _float(root.findtext(f"Image/SizeReal/Size{a}"))
            pitch = None if rng is None else rng / sizes[a]
        if pitch is None or pitch <= 0.0:
            raise _fail(path, f"no valid spacing along {a} in Header.xml", "re-export the file")
        spacing_mm[a] = pitch
    scan_time_s = _float(root.findtext("Acquisition/ScanTime"))
    stamp = _float(root.findtext(".//Timestamp"))
    return {
        "data_name": (entry.text or "").strip(),
        "shape_xyz": (sizes["X"], sizes["Y"], sizes["Z"]),
        "voxel_size_um": tuple(spacing_mm[a] * 1000.0 for a in _AXES),
        "scan_time_s": scan_time_s if scan_time_s and scan_time_s > 0 else None,
        "timestamp": stamp,
    }


def read_oct_file(
    path: Path,
    *,
    db_window: tuple[float, float] | None = None,
    dtype: npt.DTypeLike | None = None,
) -> Volume:
    """Read a ThorImage OCT ``.oct`` file as a ``Volume`` (x fast, y slow, z depth; µm; counts).

    ``db_window``/``dtype``: the dB → counts mapping; None takes the one recorded in the file
    (``octservo.json``, files we wrote), else 0–70 dB and uint8. Raises ``DeviceError`` saying
    what is wrong and what to do for a file that is missing, not a zip, damaged, or holds no
    processed volume."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise _fail(path, "no such file", "check the path") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise _fail(
            path, f"not a readable zip archive ({exc})", "an .oct file is one: re-export it"
        ) from None
    with zf:
        try:
            return _read_open(path, zf, db_window=db_window, dtype=dtype)
        except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as exc:
            raise _fail(path, f"damaged archive ({exc})", "re-export or re-copy the file") from None


def _read_open(
    path: Path,
    zf: zipfile.ZipFile,
    *,
    db_window: tuple[float, float] | None,
    dtype: npt.DTypeLike | None,
) -> Volume:
    header_info = _member(zf, HEADER_NAME)
    if header_info is None:
        raise _fail(path, "no (single) Header.xml in the archive", "is it a ThorImage .oct file?")
    header = _parse_header(path, zf.read(header_info))
    ours: dict[str, Any] = {}
    ours_info = _member(zf, OCTSERVO_NAME)
    if ours_info is not None:
        try:
            ours = json.loads(zf.read(ours_info).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _fail(path, f"octservo.json is damaged ({exc})", "re-record the file") from None
    window = _check_window(db_window or tuple(ours.get("db_window") or DEFAULT_DB_WINDOW))
    d = _count_dtype(dtype or _COUNT_DTYPES.get(str(ours.get("dtype")), np.dtype(np.uint8)))
    nx, ny, nz = header["shape_xyz"]
    info = _member(zf, header["data_name"])
    if info is None:
        raise _fail(
            path,
            f"Header.xml names {header['data_name']} but it is not in the archive",
            "re-export it",
        )
    if info.file_size != nx * ny * nz * _F32.itemsize:
        raise _fail(
            path,
            f"Intensity.data has {info.file_size} bytes, the header's {nx}x{ny}x{nz} float32 "
            f"grid needs {nx * ny * nz * 4}",
            "the file is truncated or its header wrong: re-export it",
        )
    data = np.empty((nx, ny, nz), dtype=d)
    bscan = np.empty((nx, nz), dtype=_F32)  # one B-scan at a time: bounded memory
    view = bscan.data.cast("B")
    with zf.open(info) as f:
        assert isinstance(f, io.BufferedIOBase)  # a ZipExtFile (typeshed says IO[bytes])
        for j in range(ny):
            got = 0
            while got < len(view):
                n = f.readinto(view[got:])
                if not n:
                    raise _fail(path, "Intensity.data ends early", "re-export the file")
                got += n
            if not np.isfinite(bscan).all():
                raise _fail(path, f"B-scan {j} holds NaN or infinite dB", "re-export the file")
            data[:, j, :] = db_to_counts(bscan, window=window, dtype=d)
    return Volume(
        data=data,
        voxel_size_um=header["voxel_size_um"],
        acquired_at=_acquired_at(path, ours, header),
        metadata=_metadata(path, ours, header, window),
    )


def _acquired_at(path: Path, ours: dict[str, Any], header: dict[str, Any]) -> dt.datetime:
    if ours.get("acquired_at"):
        return dt.datetime.fromisoformat(ours["acquired_at"])
    if header["timestamp"] is not None:
        return dt.datetime.fromtimestamp(header["timestamp"], dt.UTC)
    return dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC)  # the best left


def _metadata(
    path: Path, ours: dict[str, Any], header: dict[str, Any], window: tuple[float, float]
) -> dict[str, Any]:
    meta = dict(ours.get("metadata") or {})
    if "acquisition_s" not in meta and header["scan_time_s"] is not None:
        meta["acquisition_s"] = header["scan_time_s"]
    meta.update(source_file=path.name, source_format="thorlabs-oct", db_window=list(window))
    return meta


# --- writing ----------------------------------------------------------------------------------


def _header_xml(volume: Volume, *, scan_time_s: float | None) -> bytes:
    nx, ny, nz = volume.shape
    sizes = {"X": nx, "Y": ny, "Z": nz}
    pitch_mm = dict(zip(_AXES, (s / 1000.0 for s in volume.voxel_size_um), strict=True))
    order = ("Z", "X", "Y")  # ThorImage lists the axes in storage order
    root = ET.Element("Ocity", version="1.0")
    acq = ET.SubElement(root, "Acquisition")
    if scan_time_s is not None:
        ET.SubElement(acq, "ScanTime", Unit="s").text = repr(float(scan_time_s))
    image = ET.SubElement(root, "Image", Type="Processed")
    ET.SubElement(image, "AxisOrder").text = "ZXYT"
    for tag, values, unit in (
        ("SizePixel", {a: str(sizes[a]) for a in order}, None),
        ("SizeReal", {a: repr(pitch_mm[a] * sizes[a]) for a in order}, "mm"),
        ("PixelSpacing", {a: repr(pitch_mm[a]) for a in order}, "mm"),
    ):
        el = ET.SubElement(image, tag, {"Unit": unit} if unit else {})
        for a in order:
            ET.SubElement(el, f"Size{a}").text = values[a]
    files = ET.SubElement(root, "DataFiles")
    attrs = {"Type": "Real", "BytesPerPixel": "4"}
    for a in order:
        attrs[f"Size{a}"] = str(sizes[a])
        attrs[f"Range{a}"] = repr(pitch_mm[a] * sizes[a])
    ET.SubElement(files, "DataFile", attrs).text = "data\\Intensity.data"
    meta = ET.SubElement(root, "MetaInfo")
    ET.SubElement(meta, "Comment").text = "written by octservo"
    ET.SubElement(meta, "Timestamp").text = str(int(volume.acquired_at.timestamp()))
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def write_oct_file(
    path: Path,
    volume: Volume,
    *,
    db_window: tuple[float, float] = DEFAULT_DB_WINDOW,
    compress: bool = False,
) -> None:
    """Write ``volume`` as a ThorImage-layout ``.oct`` file at ``path`` (atomically; never
    overwrites). Counts become dB through ``db_window`` (exactly invertible, see the module
    docstring). ``compress``: deflate the members (ThorImage reads both; stored is several
    times faster to read back, and speckle leaves little to gain)."""
    data: npt.NDArray[np.unsignedinteger] = np.asarray(volume.data)
    _count_dtype(data.dtype)
    if data.ndim != 3:
        raise ValueError(f"a C-scan is a 3D array, not {data.shape}")
    window = _check_window(db_window)
    acq = volume.metadata.get("acquisition_s")
    scan_time_s = float(acq) if isinstance(acq, int | float) and math.isfinite(acq) else None
    ours = {
        "format_version": FORMAT_VERSION,
        "db_window": list(window),
        "dtype": str(data.dtype),
        "acquired_at": volume.acquired_at.isoformat(),
        "metadata": to_jsonable(volume.metadata),
    }
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_writer(Path(path)) as f, zipfile.ZipFile(f, "w", compression=method) as zf:
        zf.writestr(HEADER_NAME, _header_xml(volume, scan_time_s=scan_time_s))
        with zf.open(INTENSITY_NAME, "w", force_zip64=True) as member:
            for j in range(data.shape[1]):
                member.write(counts_to_db(data[:, j, :], window=window).tobytes())
        zf.writestr(OCTSERVO_NAME, json.dumps(ours, indent=1))
