"""Volume files (issue 10, point 3): Thorlabs ``.oct`` in ThorImage's layout, ``.npy`` with a
voxel-size sidecar, NRRD and our OME-Zarr read back in octservo's axis order, units and
dtype; bad files fail with errors that say what to do."""

from __future__ import annotations

import datetime as dt
import json
import struct
import zipfile
from pathlib import Path

import nrrd
import numpy as np
import pytest

from server.devices.files.octfile import INTENSITY_NAME
from server.devices.files.omezarr import write_volume
from server.devices.files.readers import (
    DEFAULT_DB_WINDOW,
    counts_to_db,
    db_to_counts,
    read_volume,
    write_oct_file,
)
from server.devices.interfaces import DeviceError, Volume

NX, NY, NZ = 6, 4, 10
PITCH_MM = (0.02, 0.025, 0.00346)  # x, y, z


def db_at(z: int, x: int, y: int) -> float:
    """A dB value that encodes the voxel's position (so orientation errors show)."""
    return 1.0 + 0.5 * z + 5.0 * x + 13.0 * y  # 1–69.5 dB on the grid above


def thorlabs_header(
    *,
    nx: int = NX,
    ny: int = NY,
    nz: int = NZ,
    pixel_spacing: bool = True,
    data_name: str = "data\\Intensity.data",
    extra: str = "",
) -> bytes:
    """A Header.xml shaped like ThorImage OCT's (attributes in its order: Z, X, Y)."""
    rz, rx, ry = (nz * PITCH_MM[2], nx * PITCH_MM[0], ny * PITCH_MM[1])
    spacing = (
        f"<PixelSpacing><SizeZ>{PITCH_MM[2]}</SizeZ><SizeX>{PITCH_MM[0]}</SizeX>"
        f"<SizeY>{PITCH_MM[1]}</SizeY></PixelSpacing>"
        if pixel_spacing
        else ""
    )
    return f"""<?xml version="1.0" encoding="utf-8"?>
<Ocity version="1.0">
 <Acquisition><RefractiveIndex>1.0</RefractiveIndex><ScanTime>1.25</ScanTime></Acquisition>
 <Image Type="Processed"><AxisOrder>ZXYT</AxisOrder>
  <SizePixel><SizeZ>{nz}</SizeZ><SizeX>{nx}</SizeX><SizeY>{ny}</SizeY></SizePixel>
  {spacing}{extra}
 </Image>
 <DataFiles>
  <DataFile Type="Raw" SizeZ="2048" SizeX="{nx}" BytesPerPixel="2">data\\Spectral0.data</DataFile>
  <DataFile Type="Real" SizeZ="{nz}" SizeX="{nx}" SizeY="{ny}" RangeZ="{rz}" RangeX="{rx}"
   RangeY="{ry}" BytesPerPixel="4">{data_name}</DataFile>
 </DataFiles>
</Ocity>""".encode()


def thorlabs_payload(nx: int = NX, ny: int = NY, nz: int = NZ) -> bytes:
    """Intensity.data as ThorImage stores it: float32, depth fastest, then x, then y."""
    return b"".join(
        struct.pack("<f", db_at(z, x, y)) for y in range(ny) for x in range(nx) for z in range(nz)
    )


def write_thorlabs(
    path: Path,
    *,
    header: bytes | None = None,
    payload: bytes | None = None,
    member: str = "data/Intensity.data",
    compression: int = zipfile.ZIP_DEFLATED,
) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        zf.writestr("Header.xml", thorlabs_header() if header is None else header)
        zf.writestr(member, thorlabs_payload() if payload is None else payload)
        zf.writestr("data/Spectral0.data", b"\0" * 64)
    return path


def expected_counts() -> np.ndarray:
    x, y, z = np.meshgrid(np.arange(NX), np.arange(NY), np.arange(NZ), indexing="ij")
    return np.floor(db_at(z, x, y) * 255.0 / 70.0 + 0.5).astype(np.uint8)  # 0–70 dB, rounded


def a_volume(shape=(7, 5, 12), dtype=np.uint8, seed=0) -> Volume:
    top = np.iinfo(dtype).max
    data = np.random.default_rng(seed).integers(0, top + 1, size=shape, dtype=dtype)
    data[0, 0, :] = np.arange(shape[2]) * (top // shape[2])  # a known ramp along depth
    return Volume(
        data=data,
        voxel_size_um=(20.0, 9000.0 / 113, 3.46),
        acquired_at=dt.datetime(2026, 12, 16, 18, 0, 0, 123456, tzinfo=dt.UTC),
        metadata={"driver": "simulated", "preset": "quarter", "acquisition_s": 0.15},
    )


# --- Thorlabs .oct --------------------------------------------------------------------------


@pytest.mark.parametrize("member", ["data/Intensity.data", "data\\Intensity.data"])
@pytest.mark.parametrize("pixel_spacing", [True, False], ids=["PixelSpacing", "Range"])
def test_thorimage_layout_reads_at_the_right_shape_spacing_and_orientation(
    tmp_path, member, pixel_spacing
) -> None:
    path = write_thorlabs(
        tmp_path / "scan.oct", header=thorlabs_header(pixel_spacing=pixel_spacing), member=member
    )
    volume = read_volume(path)
    assert volume.shape == (NX, NY, NZ)  # x fast, y slow, z depth
    np.testing.assert_allclose(volume.voxel_size_um, [p * 1000.0 for p in PITCH_MM], rtol=1e-12)
    assert volume.data.dtype == np.uint8 and volume.data.flags.c_contiguous
    np.testing.assert_array_equal(volume.data, expected_counts())
    # The corners name the axes: +x is +5 dB, +y +13 dB, +z +0.5 dB.
    assert volume.data[1, 0, 0] - volume.data[0, 0, 0] == round(5 * 255 / 70)
    assert volume.data[0, 1, 0] - volume.data[0, 0, 0] == round(13 * 255 / 70)
    assert volume.metadata["acquisition_s"] == 1.25  # the header's ScanTime
    assert volume.metadata["source_format"] == "thorlabs-oct"


def test_a_db_window_and_uint16_are_chosen_by_the_caller(tmp_path) -> None:
    path = write_thorlabs(tmp_path / "scan.oct")
    volume = read_volume(path, db_window=(0.0, 100.0), dtype=np.uint16)
    assert volume.data.dtype == np.uint16
    assert volume.data[1, 2, 3] == int(db_at(3, 1, 2) * 65535 / 100 + 0.5)


def test_db_mapping_is_exactly_invertible_on_the_count_grid() -> None:
    for dtype, window in ((np.uint8, DEFAULT_DB_WINDOW), (np.uint16, (-12.5, 81.0))):
        counts = np.arange(np.iinfo(dtype).max + 1, dtype=dtype).reshape(1, 1, -1)
        db = counts_to_db(counts, window=window)
        assert db.dtype == np.float32
        assert db[0, 0, 0] == window[0] and db[0, 0, -1] == pytest.approx(window[1])
        np.testing.assert_array_equal(db_to_counts(db, window=window, dtype=dtype), counts)
    # Outside the window it saturates rather than wraps.
    np.testing.assert_array_equal(db_to_counts(np.array([[-5.0, 35.0, 99.0]])), [[0, 128, 255]])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_write_oct_file_round_trips_and_uses_thorimage_layout(tmp_path, dtype) -> None:
    volume = a_volume(dtype=dtype)
    path = tmp_path / "0000.oct"
    write_oct_file(path, volume)
    back = read_volume(path)
    np.testing.assert_array_equal(back.data, volume.data)
    assert back.data.dtype == dtype
    assert back.voxel_size_um == pytest.approx(volume.voxel_size_um, rel=1e-12)
    assert back.acquired_at == volume.acquired_at
    assert back.metadata["preset"] == "quarter" and back.metadata["acquisition_s"] == 0.15
    # Read the archive independently: ThorImage's names, sizes and depth-fastest float32 dB.
    nx, ny, nz = volume.shape
    with zipfile.ZipFile(path) as zf:
        header = zf.read("Header.xml").decode()
        raw = np.frombuffer(zf.read(INTENSITY_NAME), dtype="<f4").reshape(ny, nx, nz)
    assert f'SizeX="{nx}"' in header and f'SizeY="{ny}"' in header and f'SizeZ="{nz}"' in header
    assert "data\\Intensity.data</DataFile>" in header and "<AxisOrder>ZXYT" in header
    top = np.iinfo(dtype).max
    np.testing.assert_allclose(raw[2, 3, :], volume.data[3, 2, :] * 70.0 / top, rtol=1e-6)
    with pytest.raises(FileExistsError):  # recordings are never overwritten
        write_oct_file(path, volume)


# --- npy + sidecar, NRRD, OME-Zarr ---------------------------------------------------------------


def test_npy_with_sidecar_round_trips(tmp_path) -> None:
    volume = a_volume()
    np.save(tmp_path / "v.npy", volume.data)
    (tmp_path / "v.json").write_text(
        json.dumps({"voxel_size_um": list(volume.voxel_size_um), "acquisition_s": 0.5})
    )
    back = read_volume(tmp_path / "v.npy")
    np.testing.assert_array_equal(back.data, volume.data)
    assert back.voxel_size_um == volume.voxel_size_um
    assert back.metadata["acquisition_s"] == 0.5


def test_float_npy_is_taken_as_db(tmp_path) -> None:
    np.save(tmp_path / "f.npy", np.full((2, 3, 4), 35.0, dtype=np.float32))
    (tmp_path / "f.json").write_text('{"voxel_size_um": [10, 10, 2]}')
    assert np.all(read_volume(tmp_path / "f.npy").data == 128)


@pytest.mark.parametrize("style", ["space directions mm", "spacings um"])
def test_nrrd_round_trips_with_its_spacing(tmp_path, style) -> None:
    volume = a_volume(dtype=np.uint16)
    mm = [s / 1000.0 for s in volume.voxel_size_um]
    if style == "space directions mm":
        header = {"space": "right-anterior-superior", "space directions": np.diag(mm)}
    else:
        header = {"spacings": list(volume.voxel_size_um), "space units": ["um", "um", "um"]}
    nrrd.write(str(tmp_path / "v.nrrd"), volume.data, header)  # axes fastest first: x, y, z
    back = read_volume(tmp_path / "v.nrrd")
    np.testing.assert_array_equal(back.data, volume.data)
    assert back.voxel_size_um == pytest.approx(volume.voxel_size_um, rel=1e-9)


def test_ome_zarr_from_the_store_reads_back(tmp_path) -> None:
    volume = a_volume()
    write_volume(tmp_path / "v.zarr", volume)
    back = read_volume(tmp_path / "v.zarr")
    np.testing.assert_array_equal(back.data, volume.data)
    assert back.voxel_size_um == volume.voxel_size_um
    assert back.metadata["source_format"] == "ome-zarr"


# --- bad files ---------------------------------------------------------------------------------


def _zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def _corrupt(path: Path) -> Path:
    good = write_thorlabs(path, compression=zipfile.ZIP_STORED)
    blob = bytearray(good.read_bytes())
    at = blob.index(thorlabs_payload()[:16]) + 40
    blob[at] ^= 0xFF  # a flipped bit in Intensity.data: the CRC no longer matches
    path.write_bytes(bytes(blob))
    return path


BAD_FILES = {
    "missing": (lambda p: p, "no such file"),
    "not a zip": (lambda p: (p.write_bytes(b"hello"), p)[1], "not a readable zip"),
    "truncated": (
        lambda p: (p.write_bytes(write_thorlabs(p).read_bytes()[:-60]), p)[1],
        "not a readable zip",
    ),
    "crc error": (_corrupt, "damaged archive"),
    "raw spectra only": (
        lambda p: _zip(p, {"Header.xml": thorlabs_header(data_name="data\\Other.data")}),
        "processed data",
    ),
    "no header": (lambda p: _zip(p, {"data/Intensity.data": b""}), "Header.xml"),
    "bad xml": (lambda p: _zip(p, {"Header.xml": b"<Ocity><DataFiles>"}), "not valid XML"),
    "doctype": (
        lambda p: _zip(p, {"Header.xml": b'<!DOCTYPE x [<!ENTITY a "b">]><Ocity/>'}),
        "DOCTYPE",
    ),
    "one B-scan": (
        lambda p: write_thorlabs(p, header=thorlabs_header(ny=1), payload=thorlabs_payload(ny=1)),
        "acquire a 3D",
    ),
    "short data": (lambda p: write_thorlabs(p, payload=thorlabs_payload()[:-4]), "truncated"),
    "nan": (
        lambda p: write_thorlabs(p, payload=struct.pack("<f", np.nan) + thorlabs_payload()[4:]),
        "NaN",
    ),
    "axis order": (
        lambda p: write_thorlabs(p, header=thorlabs_header().replace(b"ZXYT", b"XYZT")),
        "default order",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_oct_files_fail_with_what_to_do(tmp_path, case) -> None:
    make, words = BAD_FILES[case]
    path = make(tmp_path / "scan.oct")
    with pytest.raises(DeviceError, match=r"scan\.oct") as err:
        read_volume(path)
    assert words in str(err.value)
    assert ";" in str(err.value)  # what happened; what to do


def test_other_bad_inputs_fail_clearly(tmp_path) -> None:
    np.save(tmp_path / "v.npy", np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(DeviceError, match=r'write v\.json beside it with \{"voxel_size_um"'):
        read_volume(tmp_path / "v.npy")
    (tmp_path / "v.json").write_text('{"voxel_size_um": [1, 2]}')
    with pytest.raises(DeviceError, match="three positive voxel pitches"):
        read_volume(tmp_path / "v.npy")
    np.save(tmp_path / "i.npy", np.zeros((2, 2, 2), np.int32))
    (tmp_path / "i.json").write_text('{"voxel_size_um": [1, 2, 3]}')
    with pytest.raises(DeviceError, match="int32 voxels; store uint8/uint16"):
        read_volume(tmp_path / "i.npy")
    (tmp_path / "v.tif").write_bytes(b"II*\0")
    with pytest.raises(DeviceError, match=r"unknown volume format \.tif"):
        read_volume(tmp_path / "v.tif")
    (tmp_path / "folder").mkdir()
    with pytest.raises(DeviceError, match="not an OME-Zarr volume"):
        read_volume(tmp_path / "folder")
    rotated = np.array([[0.0, 0.02, 0.0], [0.02, 0.0, 0.0], [0.0, 0.0, 0.003]])
    nrrd.write(
        str(tmp_path / "r.nrrd"), np.zeros((2, 2, 2), np.uint8), {"space directions": rotated}
    )
    with pytest.raises(DeviceError, match="axis-aligned"):
        read_volume(tmp_path / "r.nrrd")
