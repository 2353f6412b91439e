"""The viewer's comparison images (issue 12, point 5): a follow-up laid on its reference by
the residual pose, their difference, and the distance map; on volumes whose tissue is an
analytic function, so that the moved follow-up is known exactly."""

from __future__ import annotations

import datetime as dt
import io

import numpy as np
from PIL import Image

from server.devices.interfaces import Volume
from server.geometry.transforms import apply_T, invert_T, pose_to_T
from server.services.aligned import (
    T_fu_ref,
    aligned_plane,
    compare_png,
    difference_rgb,
    distance_map_png,
)
from server.services.slices import render_slice, slice_plane

SHAPE = (48, 40, 80)
VOXEL_UM = (20.0, 20.0, 5.0)
#: Where the reference saw the sample, and the follow-up (the residual: 46 µm and 2°).
T_OCT_REF = pose_to_T([0.48, 0.40, 0.20, 0.0, 0.0, 0.0])
T_OCT_FU = pose_to_T([0.50, 0.44, 0.21, 0.5, -1.0, 1.5])


def tissue(p_sample_mm: np.ndarray) -> np.ndarray:
    """Counts of tissue at points of the sample's frame: a bright wavy surface at z = 0 over
    a decaying bulk (smooth: resampling it twice changes little)."""
    x, y, z = p_sample_mm[..., 0], p_sample_mm[..., 1], p_sample_mm[..., 2]
    surface = 0.02 * np.sin(8.0 * x) * np.cos(6.0 * y)
    dz = z - surface
    top = 110.0 * np.exp(-0.5 * (dz / 0.012) ** 2)
    bulk = np.where(dz > 0, 30.0 * np.exp(-dz / 0.08), 0.0)
    lateral = 1.0 + 0.5 * np.sin(11.0 * x + 3.0 * y)  # structure across, so shifts show
    return np.clip(20.0 + lateral * (top + bulk), 0, 255)


def scan(T_oct_sample: np.ndarray) -> Volume:
    d = np.asarray(VOXEL_UM) / 1000.0
    axes = [(np.arange(n) + 0.5) * s for n, s in zip(SHAPE, d, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    p = apply_T(invert_T(T_oct_sample), grid.reshape(-1, 3)).reshape(grid.shape)
    data = np.rint(tissue(p)).astype(np.uint8)
    metadata = {"db_window": [-10.0, 60.0]}
    return Volume(data, VOXEL_UM, dt.datetime.now(dt.UTC), metadata=metadata)


REF, FU = scan(T_OCT_REF), scan(T_OCT_FU)


def _interior(a: np.ndarray, margin: int = 6) -> np.ndarray:
    return a[margin:-margin, margin:-margin]


def test_the_residual_pose_lays_the_follow_up_on_the_reference() -> None:
    T = T_fu_ref(T_OCT_FU, T_OCT_REF)
    for axis, index in (("y", 20), ("x", 24), ("enface", 42), ("surface", None)):
        ref = slice_plane(REF, axis, 0 if index is None else index)[0].astype(float)
        aligned = aligned_plane(FU, REF, T_fu_ref=T, axis=axis, index=index)
        unaligned = aligned_plane(FU, REF, T_fu_ref=np.eye(4), axis=axis, index=index)
        assert aligned.shape == ref.shape
        err = np.abs(_interior(aligned) - _interior(ref)).mean()
        err_unaligned = np.abs(_interior(unaligned) - _interior(ref)).mean()
        # Aligned, only interpolation is left (a few counts); unaligned, the 2° and 46 µm
        # residual move the surface by several voxels.
        assert err < 0.25 * err_unaligned, (axis, err, err_unaligned)
        assert err < 6.0, (axis, err)


def test_overlay_and_difference_images_on_the_reference_pixels() -> None:
    T = T_fu_ref(T_OCT_FU, T_OCT_REF)
    size = Image.open(io.BytesIO(render_slice(REF, axis="y", index=20))).size
    for view in ("overlay", "difference", "followup"):
        png = compare_png(FU, REF, T_fu_ref=T, axis="y", index=20, view=view, db_per_count=0.27)
        assert Image.open(io.BytesIO(png)).size == size, view
    # Overlay: R and B are the reference's slice, G the aligned follow-up.
    overlay = np.asarray(
        Image.open(
            io.BytesIO(
                compare_png(
                    FU, REF, T_fu_ref=T, axis="y", index=20, view="overlay", db_per_count=None
                )
            )
        )
    ).astype(int)
    grey = np.asarray(Image.open(io.BytesIO(render_slice(REF, axis="y", index=20)))).astype(int)
    np.testing.assert_array_equal(overlay[..., 0], grey[..., 0])
    np.testing.assert_array_equal(overlay[..., 2], grey[..., 0])
    assert np.abs(_interior(overlay[..., 1] - overlay[..., 0], 10)).mean() < 10


def test_difference_is_black_where_equal_green_brighter_magenta_dimmer() -> None:
    ref = np.full((20, 30), 100.0, dtype=np.float32)
    fu = ref.copy()
    fu[:, 20:] += 40.0  # 40 counts brighter: 10.9 dB at 0.273 dB per count
    fu[:, :5] -= 200.0  # far dimmer: beyond the -20 dB end
    rgb = difference_rgb(ref, fu, db_per_count=70 / 255)
    assert tuple(rgb[10, 12]) == (0, 0, 0)
    r, g, b = (int(v) for v in rgb[10, 26])
    assert r == b == 0 and abs(g - 255 * 40 * 70 / 255 / 20) <= 2
    assert tuple(rgb[10, 1]) == (255, 0, 255)


def test_distance_map_colours_each_point_where_it_is_seen_from_above() -> None:
    d = np.asarray(VOXEL_UM) / 1000.0
    points = np.array([[(3 + 0.5) * d[0], (5 + 0.5) * d[1], 0.2], [40.2 * d[0], 8.7 * d[1], 0.3]])
    colors = np.array([[255, 0, 0], [0, 0, 255]], dtype=np.uint8)
    png = distance_map_png(
        points,
        [0.001, 0.05],
        followup=None,
        shape_xyz=SHAPE,
        voxel_size_um=VOXEL_UM,
        colors=colors,
    )
    img = np.asarray(Image.open(io.BytesIO(png)))
    assert img.shape[:2] == (SHAPE[1], SHAPE[0])  # rows y, cols x, square 20 µm pixels
    assert tuple(img[5, 3]) == (255, 0, 0) and tuple(img[8, 40]) == (0, 0, 255)
    assert tuple(img[20, 20]) == (0, 0, 0)
