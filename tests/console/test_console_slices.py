"""The biopsy viewer's images: ``GET …/slices`` on a synthetic C-scan with a known structure
(bright walls every 0.2 mm along x and along y, a thin layer 0.3 mm deep, anisotropic voxels
of 20 x 25 x 5 µm). The PNG's pixels are square in mm, the walls and the layer land where
the voxel size puts them, and the scale bar is as long as it says."""

from __future__ import annotations

import datetime as dt
import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from kits.api_testkit import Api, issue_tokens, make_settings
from kits.console_testkit import console_app
from PIL import Image

from server.devices.interfaces import Volume
from server.store import open_database
from server.store import repository as repo

VOXEL_UM = (20.0, 25.0, 5.0)
SHAPE = (60, 48, 100)  # 1.2 x 1.2 x 0.5 mm
WALL_EVERY_MM = 0.2
WALL_X_VOX, WALL_Y_VOX = 10, 8  # 0.2 mm / 20 µm and 0.2 mm / 25 µm
WALL_DEPTH_VOX = (20, 80)
LAYER_VOX = 60  # 0.300–0.305 mm deep
BACKGROUND, WALL, LAYER = 20, 200, 230
NICE_MM = (0.05, 0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 5.0)


def synthetic_volume() -> Volume:
    data = np.full(SHAPE, BACKGROUND, dtype=np.uint8)
    z0, z1 = WALL_DEPTH_VOX
    data[::WALL_X_VOX, :, z0:z1] = WALL
    data[:, ::WALL_Y_VOX, z0:z1] = WALL
    data[:, :, LAYER_VOX] = LAYER
    return Volume(data=data, voxel_size_um=VOXEL_UM, acquired_at=dt.datetime.now(dt.UTC))


@pytest.fixture(scope="module")
def slices(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, int]]:
    settings = make_settings(tmp_path_factory.mktemp("slices"))
    tokens = issue_tokens(settings)
    with open_database(settings.data_dir) as db, db.session() as s:
        patient = repo.create_patient(s, external_id="SYNTH-1", actor="test")
        sample = repo.create_sample(s, patient=patient, label="phantom", kind="phantom", actor="t")
        biopsy = repo.create_biopsy(
            s,
            sample=sample,
            role="reference",
            volume=synthetic_volume(),
            cloud_points=np.zeros((10, 3)),
            T_oct_sample=np.eye(4),
            robot_q=np.zeros(6),
            quality={"n_points": 10},
            device_settings={"preset": "synthetic"},
            acquired_by="test",
            data_dir=Path(settings.data_dir),
        )
        biopsy_id = biopsy.id
    with TestClient(console_app(settings)) as client:
        yield Api(client=client, tokens=tokens), biopsy_id


def fetch(api: Api, biopsy_id: int, axis: str, index: int) -> np.ndarray:
    r = api.get(f"/api/v1/biopsies/{biopsy_id}/slices?axis={axis}&index={index}", role="viewer")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    return np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"))


def peak_centres(profile: np.ndarray, threshold: float) -> np.ndarray:
    """Centres (px) of the runs of ``profile`` above ``threshold``."""
    above = np.concatenate([[False], profile > threshold, [False]])
    edges = np.flatnonzero(np.diff(above.astype(int)))
    starts, ends = edges[::2], edges[1::2]
    return (starts + ends - 1) / 2.0


def scale_bar_mm(rgb: np.ndarray, mm_per_px: float) -> float:
    """Length of the white bar in the image's bottom rows."""
    h = rgb.shape[0]
    white = np.all(rgb == 255, axis=2)
    rows = [r for r in range(h - h // 8 - 4, h) if white[r].any()]
    assert rows, "no scale bar"
    run = max(int(white[r].sum()) for r in rows)
    return run * mm_per_px


def test_bscan_pixels_are_square_millimetres_at_the_voxel_scale(slices: tuple[Api, int]) -> None:
    api, bid = slices
    fov = [n * v / 1000 for n, v in zip(SHAPE, VOXEL_UM, strict=True)]
    # axis=y: a B-scan along x (across) and depth (down), at a y between two walls.
    rgb = fetch(api, bid, "y", 5)
    h, w, _ = rgb.shape
    mm_x, mm_z = fov[0] / w, fov[2] / h
    assert mm_x == pytest.approx(mm_z, rel=0.01)  # square pixels: the physical aspect
    assert mm_x == pytest.approx(min(VOXEL_UM[0], VOXEL_UM[2]) / 1000, rel=0.01)
    z0 = WALL_DEPTH_VOX[0]
    band = rgb[int(z0 * VOXEL_UM[2] / 1000 / mm_z) + 2 : int(LAYER_VOX * 0.9), :, 0]
    walls = peak_centres(band.mean(axis=0), (BACKGROUND + WALL) / 2)
    assert len(walls) == SHAPE[0] // WALL_X_VOX
    np.testing.assert_allclose(np.diff(walls) * mm_x, WALL_EVERY_MM, rtol=0.02)
    np.testing.assert_allclose(walls[0] * mm_x, VOXEL_UM[0] / 2000, atol=mm_x)  # voxel centre
    # The layer's depth, read in a column between two walls.
    between = int((WALL_X_VOX / 2 + 0.5) * VOXEL_UM[0] / 1000 / mm_x)
    (layer,) = peak_centres(rgb[:, between, 0].astype(float), (BACKGROUND + LAYER) / 2)
    assert layer * mm_z == pytest.approx((LAYER_VOX + 0.5) * VOXEL_UM[2] / 1000, abs=mm_z)
    bar = scale_bar_mm(rgb, mm_x)
    # Within a pixel (a drawn rectangle's edges are inclusive) of a round length: 0.2 mm, a
    # fifth of the 1.2 mm width rounded down.
    assert bar == pytest.approx(0.2, abs=1.01 * mm_x)
    assert min(NICE_MM, key=lambda v: abs(v - bar)) == 0.2


def test_other_bscan_and_en_face_follow_their_own_voxel_pitch(slices: tuple[Api, int]) -> None:
    api, bid = slices
    fov = [n * v / 1000 for n, v in zip(SHAPE, VOXEL_UM, strict=True)]
    # axis=x: y across (25 µm voxels), depth down, at an x between two walls.
    rgb = fetch(api, bid, "x", 5)
    h, w, _ = rgb.shape
    mm_y, mm_z = fov[1] / w, fov[2] / h
    assert mm_y == pytest.approx(mm_z, rel=0.01)
    rows = slice(int(0.15 / mm_z), int(0.28 / mm_z))
    walls = peak_centres(rgb[rows, :, 0].mean(axis=0), (BACKGROUND + WALL) / 2)
    assert len(walls) == SHAPE[1] // WALL_Y_VOX
    np.testing.assert_allclose(np.diff(walls) * mm_y, WALL_EVERY_MM, rtol=0.02)
    # En face, inside the walls' depth: a grid of 0.2 mm both ways, x across and y down.
    rgb = fetch(api, bid, "enface", 40)
    h, w, _ = rgb.shape
    mm_x, mm_y = fov[0] / w, fov[1] / h
    assert mm_x == pytest.approx(mm_y, rel=0.01)
    top_left = rgb[: h // 2, : w // 2, 0].astype(float)  # clear of the scale bar
    for profile, pitch in ((top_left.mean(axis=0), mm_x), (top_left.mean(axis=1), mm_y)):
        centres = peak_centres(profile, 100)
        assert len(centres) >= 2
        np.testing.assert_allclose(np.diff(centres) * pitch, WALL_EVERY_MM, rtol=0.05)
    # Out of range is a problem that names the range, not a crash.
    r = api.get(f"/api/v1/biopsies/{bid}/slices?axis=enface&index={SHAPE[2]}", role="viewer")
    assert r.status_code == 422
    assert f"0..{SHAPE[2] - 1}" in r.json()["detail"]


def test_slice_cache_reads_a_volume_once_and_forgets_a_deleted_one() -> None:
    import datetime as dt

    import numpy as np

    from server.devices.interfaces import Volume
    from server.services.slices import SliceCache, render_slice

    volume = Volume(
        np.random.default_rng(0).integers(0, 255, (20, 30, 40), dtype=np.uint8),
        (20.0, 20.0, 5.0),
        dt.datetime.now(dt.UTC),
    )
    loads: list[int] = []

    def load() -> Volume:
        loads.append(1)
        return volume

    cache = SliceCache(max_images=8, max_volumes=1)
    key = ("data", 1, "sha")
    first = cache.png(key, axis="y", index=3, load=load)
    assert first == render_slice(volume, axis="y", index=3)
    assert cache.png(key, axis="y", index=3, load=load) is first  # the image itself
    cache.png(key, axis="x", index=5, load=load)  # another image, same volume
    assert len(loads) == 1
    cache.forget(key)
    cache.png(key, axis="y", index=3, load=load)
    assert len(loads) == 2


def test_surface_view_is_the_brightest_sample_of_each_ascan(slices: tuple[Api, int]) -> None:
    """``axis=surface``: the en-face view from above (the maximum over depth), at the x-y
    aspect, whatever ``index`` says; the layer at 0.3 mm (the brightest) fills it."""
    api, bid = slices
    rgb = fetch(api, bid, "surface", 0)
    h, w, _ = rgb.shape
    fov = [n * v / 1000 for n, v in zip(SHAPE, VOXEL_UM, strict=True)]
    assert fov[0] / w == pytest.approx(fov[1] / h, rel=0.01)
    top_left = rgb[: h // 2, : w // 2, 0].astype(float)  # clear of the scale bar
    assert np.median(top_left) == pytest.approx(LAYER, abs=3)
    same = api.get(f"/api/v1/biopsies/{bid}/slices?axis=surface&index=7", role="viewer")
    assert same.status_code == 200 and np.array_equal(
        np.asarray(Image.open(io.BytesIO(same.content)).convert("RGB")), rgb
    )
