"""A follow-up's slice laid on its reference's by the residual pose, and images of what changed.

Both C-scans are in the fixed ``oct`` frame, but the sample sits in the follow-up where the
servo left it: off the reference by the residual pose (the final estimate's error,
reference − follow-up). ``T_fu_ref = T_oct_followup · T_oct_reference⁻¹`` takes a point of
the tissue where the reference saw it to where the follow-up sees it, so the follow-up sampled
at ``T_fu_ref · p`` for each point ``p`` of a reference slice is the same tissue, pixel for
pixel (trilinear, voxel centres at ``(k + 0.5) · pitch``). The surface view (the brightest
sample of each A-scan) is sampled in the follow-up's own surface view at ``T_fu_ref`` of the
reference's brightest point of each A-scan: exact where the two surfaces coincide, which is
what the residual pose (µm, hundredths of a degree) leaves.

Images (PNG at physical aspect with a scale bar, on the reference's pixels):

- ``overlay``: reference in magenta, aligned follow-up in green: grey where both agree;
- ``difference``: aligned follow-up − reference in dB (counts where the scanner gave no dB
  scale), green where the follow-up is brighter, magenta where the reference is, black
  where they agree; both smoothed over ~3 voxels first, so speckle does not swamp it, and
  each laid on its own session's levels first (``session_levels``: its noise floor and its
  surface's brightness), so that a follow-up on a dimmer or noisier day is not a change;
- ``followup``: the aligned follow-up alone (grey, as a slice);
- ``distance_map``: the follow-up's surface points seen from above, coloured by their
  distance to the reference (viridis from 0 to the colour scale), over its surface view.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.devices.interfaces import Volume
from server.geometry.transforms import apply_T, invert_T
from server.services.slices import SliceAxis, plane_png, slice_index, slice_plane, to_uint8

CompareView = Literal["overlay", "difference", "followup"]
#: The difference image's colour scale runs to ± this many dB (counts without a dB scale).
DIFFERENCE_RANGE_DB = 20.0
DIFFERENCE_RANGE_COUNTS = 64.0
#: Gaussian σ (voxels) both slices are smoothed by before their difference.
DIFFERENCE_SMOOTHING_VOXELS = 1.0
#: A volume's surface level: this percentile of its A-scans' brightest samples (above the
#: background's A-scans, below a few specular ones).
SURFACE_PERCENTILE = 95.0
#: A volume whose surface stands less than this many counts above its floor has no levels
#: worth normalising by (an empty field of view).
MIN_LEVEL_SPAN_COUNTS = 4.0


@dataclasses.dataclass(frozen=True)
class VolumeLevels:
    """What a volume's session shows, in its counts (log-scaled: a level shift in dB is a
    shift in counts): the difference image lays each volume on these before it subtracts."""

    floor: float
    """The background: the median of the volume (most voxels hold no tissue), subsampled."""
    surface: float
    """The surface's brightness: ``SURFACE_PERCENTILE`` of the A-scans' brightest samples."""


def session_levels(volume: Volume) -> VolumeLevels | None:
    """``volume``'s noise floor and surface brightness (None when its surface does not stand
    above its floor: nothing to normalise by)."""
    data: npt.NDArray[np.integer[Any]] = np.asarray(volume.data)
    floor = float(np.median(data[::4, ::4, ::2]))  # ~1/32 of the voxels: the same median
    surface = float(np.percentile(data.max(axis=2), SURFACE_PERCENTILE))
    if not surface - floor >= MIN_LEVEL_SPAN_COUNTS:
        return None
    return VolumeLevels(floor=floor, surface=surface)


def on_levels(
    plane: npt.NDArray[np.float32], own: VolumeLevels, target: VolumeLevels
) -> npt.NDArray[np.float32]:
    """``plane`` (counts on ``own``'s levels) mapped onto ``target``'s: its floor onto the
    target's floor, its surface onto the target's surface (linear in counts, so in dB)."""
    gain = (target.surface - target.floor) / (own.surface - own.floor)
    return ((plane - np.float32(own.floor)) * np.float32(gain) + np.float32(target.floor)).astype(
        np.float32
    )


def T_fu_ref(T_oct_followup: npt.ArrayLike, T_oct_reference: npt.ArrayLike) -> np.ndarray:
    """4x4: a point of the tissue where the reference saw it → where the follow-up sees it."""
    return np.asarray(T_oct_followup, float) @ invert_T(np.asarray(T_oct_reference, float))


def _pitch_mm(volume: Volume) -> np.ndarray:
    return np.asarray(volume.voxel_size_um, dtype=np.float64) / 1000.0


def _plane_points_mm(reference: Volume, axis: SliceAxis, index: int) -> np.ndarray:
    """(rows, cols, 3) oct-frame centres of the reference slice's voxels, laid out as
    ``slices.slice_plane`` lays out its image (depth down for B-scans, y down en face)."""
    nx, ny, nz = reference.shape
    d = _pitch_mm(reference)
    cx, cy, cz = ((np.arange(n) + 0.5) * p for n, p in zip((nx, ny, nz), d, strict=True))
    if axis == "y":  # rows z, cols x
        z, x = np.meshgrid(cz, cx, indexing="ij")
        return np.stack([x, np.full_like(x, cy[index]), z], axis=-1)
    if axis == "x":  # rows z, cols y
        z, y = np.meshgrid(cz, cy, indexing="ij")
        return np.stack([np.full_like(y, cx[index]), y, z], axis=-1)
    y, x = np.meshgrid(cy, cx, indexing="ij")  # enface: rows y, cols x
    return np.stack([x, y, np.full_like(x, cz[index])], axis=-1)


def aligned_plane(
    followup: Volume,
    reference: Volume,
    *,
    T_fu_ref: npt.ArrayLike,
    axis: SliceAxis,
    index: int | None = None,
) -> npt.NDArray[np.float32]:
    """The follow-up on the reference's slice (``axis``, ``index``: as ``render_slice``), the
    tissue of each reference pixel found through ``T_fu_ref``: (rows, cols) float counts,
    0 where it falls outside the follow-up's volume."""
    index = slice_index(reference.shape, axis, index)
    T = np.asarray(T_fu_ref, dtype=np.float64)
    if axis == "surface":
        ref = np.asarray(reference.data)
        k = np.argmax(ref, axis=2)  # (nx, ny): the brightest sample of each A-scan
        nx, ny, _ = reference.shape
        d = _pitch_mm(reference)
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        p = np.stack([(i + 0.5) * d[0], (j + 0.5) * d[1], (k + 0.5) * d[2]], axis=-1)
        q = apply_T(T, p.reshape(-1, 3)) / _pitch_mm(followup) - 0.5
        top = np.asarray(followup.data).max(axis=2).astype(np.float32)
        out = ndimage.map_coordinates(
            top, q[:, :2].T, order=1, mode="constant", cval=0.0, output=np.float32
        )
        return out.reshape(nx, ny).T  # rows y, cols x, as slice_plane's surface view
    pts = _plane_points_mm(reference, axis, index)
    q = apply_T(T, pts.reshape(-1, 3)) / _pitch_mm(followup) - 0.5
    data = np.asarray(followup.data)
    out = ndimage.map_coordinates(data, q.T, order=1, mode="constant", cval=0.0, output=np.float32)
    return out.reshape(pts.shape[:2])


def compare_png(
    followup: Volume,
    reference: Volume,
    *,
    T_fu_ref: npt.ArrayLike,
    axis: SliceAxis,
    index: int | None,
    view: CompareView,
    db_per_count: float | None,
) -> bytes:
    """The PNG of ``view`` (see the module docstring) for one reference slice."""
    index = slice_index(reference.shape, axis, index)
    ref_plane, row_mm, col_mm = slice_plane(reference, axis, index)
    top = float(np.iinfo(reference.data.dtype).max)
    ref = np.asarray(ref_plane, dtype=np.float32)
    fu = aligned_plane(followup, reference, T_fu_ref=T_fu_ref, axis=axis, index=index)
    fu *= np.float32(top / float(np.iinfo(followup.data.dtype).max))
    if view == "followup":
        image = to_uint8(np.clip(np.rint(fu), 0, top).astype(np.asarray(reference.data).dtype))
    elif view == "overlay":
        r8 = to_uint8(np.asarray(ref_plane))
        f8 = to_uint8(np.clip(np.rint(fu), 0, top).astype(np.asarray(reference.data).dtype))
        image = np.stack([r8, f8, r8], axis=-1)  # R and B: reference; G: follow-up
    else:
        fu = _on_reference_levels(fu, followup, reference)
        image = difference_rgb(ref, fu, db_per_count=db_per_count)
    return plane_png(image, row_mm=row_mm, col_mm=col_mm)


def difference_plane(
    followup: Volume,
    reference: Volume,
    *,
    T_fu_ref: npt.ArrayLike,
    axis: SliceAxis,
    index: int | None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """(reference, aligned follow-up) of one reference slice, in the reference's counts,
    the follow-up on the reference's session levels: what ``difference`` subtracts."""
    index = slice_index(reference.shape, axis, index)
    ref_plane, _, _ = slice_plane(reference, axis, index)
    fu = aligned_plane(followup, reference, T_fu_ref=T_fu_ref, axis=axis, index=index)
    fu *= np.float32(np.iinfo(reference.data.dtype).max / np.iinfo(followup.data.dtype).max)
    return np.asarray(ref_plane, dtype=np.float32), _on_reference_levels(fu, followup, reference)


def _on_reference_levels(
    fu: npt.NDArray[np.float32], followup: Volume, reference: Volume
) -> npt.NDArray[np.float32]:
    """The aligned follow-up plane (in the reference's counts) on the reference's session
    levels; as it is where either volume has none."""
    ref_levels, fu_levels = session_levels(reference), session_levels(followup)
    if ref_levels is None or fu_levels is None:
        return fu
    k = float(np.iinfo(reference.data.dtype).max) / float(np.iinfo(followup.data.dtype).max)
    own = VolumeLevels(floor=fu_levels.floor * k, surface=fu_levels.surface * k)
    return on_levels(fu, own, ref_levels)


def difference_rgb(
    reference: np.ndarray, followup: np.ndarray, *, db_per_count: float | None
) -> np.ndarray:
    """(rows, cols, 3) uint8: follow-up − reference (both counts, smoothed), green up to
    +range, magenta down to −range, black at 0."""
    s = DIFFERENCE_SMOOTHING_VOXELS
    diff = ndimage.gaussian_filter(followup, s) - ndimage.gaussian_filter(reference, s)
    if db_per_count is not None:
        diff = diff * np.float32(db_per_count)
        span = DIFFERENCE_RANGE_DB
    else:
        span = DIFFERENCE_RANGE_COUNTS
    x = np.clip(diff / span, -1.0, 1.0)
    up = np.rint(255 * np.maximum(x, 0)).astype(np.uint8)
    down = np.rint(255 * np.maximum(-x, 0)).astype(np.uint8)
    return np.stack([down, up, down], axis=-1)


def distance_map_png(
    points_mm: npt.ArrayLike,
    distances_mm: npt.ArrayLike,
    *,
    followup: Volume | None,
    shape_xyz: tuple[int, int, int],
    voxel_size_um: tuple[float, float, float],
    colors: npt.NDArray[np.uint8],
) -> bytes:
    """The follow-up seen from above: each surface point's A-scan pixel in its distance's
    colour (``colors``, one per point; the farthest point of a pixel wins), over the
    follow-up's surface view dimmed to a third (``followup``; black without it)."""
    nx, ny, _ = shape_xyz
    d = np.asarray(voxel_size_um, dtype=np.float64) / 1000.0
    if followup is not None:
        grey = (to_uint8(np.asarray(followup.data).max(axis=2).T) // 3).astype(np.uint8)
        image = np.repeat(grey[:, :, None], 3, axis=2)
    else:
        image = np.zeros((ny, nx, 3), dtype=np.uint8)
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    dist = np.asarray(distances_mm, dtype=np.float64).reshape(-1)
    i = np.floor(p[:, 0] / d[0]).astype(np.int64)
    j = np.floor(p[:, 1] / d[1]).astype(np.int64)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    order = np.argsort(dist[inside], kind="stable")  # ascending: the farthest is written last
    ii, jj = i[inside][order], j[inside][order]
    image[jj, ii] = np.asarray(colors)[inside][order]
    return plane_png(image, row_mm=d[1], col_mm=d[0])
