"""Surface of a C-scan: per A-scan, the first depth where the signal passes a threshold
(SPEC §2.2; the Thorlabs "threshold tool" of the paper, section II-B).

Robust to speckle: a detection needs ``run_length`` consecutive samples above the threshold
(isolated bright noise voxels above the surface do not count), or a single sample above
``strong_threshold`` (thin, strong returns such as the metal platform, which may span fewer
samples than the run at coarse presets). The depth is refined below the voxel by
interpolating the threshold crossing between the last sample below and the first above, so
that the pose is not quantised to the voxel pitch.

Speed (a full 400 x 450 x 1024 volume is 184 MB; one pass over it costs ~13 ms): the default
implementation, ``fast`` (``surface_fast``), reads each A-scan once with a numba kernel, on
a small thread pool, and stops where its verdict is settled. The ``plain`` one (numpy,
``_extract_plain``) is its test oracle: A-scans in chunks that stay in the L2 cache, one
comparison pass and one ``argmax`` pass per chunk, the run test at the first candidate only,
the full run logic again on the few A-scans whose first candidate was an isolated bright
voxel, then the peak's refinement over gathered windows (about 7x slower on a rig volume).

The threshold can follow each volume's own noise floor (``noise_floor``, ``noise_threshold``):
a fixed byte threshold sits in the noise's tail once the floor rises (10x the noise power is
+10 dB), while the floor's mode and lower spread are measured from the background itself.
SD-OCT's specular artefacts are rejected per A-scan: a saturated surface peak, or a vertical
streak (samples above the threshold over most of the depth) gives no surface point.
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import numpy as np
import numpy.typing as npt

from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.fast import surface as surface_fast
from server.geometry.transforms import FloatArray

IntArray = npt.NDArray[np.intp]
DepthMode = Literal["crossing", "peak"]
Implementation = Literal["fast", "plain"]

#: ``extract_surface``'s implementation when the caller names none: ``fast`` (one pass per
#: A-scan, ``surface_fast``; plain where numba is missing) or ``plain`` (numpy, the oracle).
DEFAULT_IMPLEMENTATION: Implementation = "fast"

#: A-scans per chunk: 512 x 1024 samples keep the chunk and its mask within ~1 MB.
_CHUNK_VOXELS = 1 << 19
#: Samples from a detection's onset searched for a clipped (saturated) surface peak.
_PEAK_WINDOW = 8
#: A streak's share of samples above the threshold is counted at this many evenly spread
#: depths (a streak spans hundreds of samples; counting all would double the cost).
_STREAK_PROBES = 64
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0


def _pool(workers: int) -> ThreadPoolExecutor:
    """A module-wide pool, grown when a caller asks for more threads."""
    global _POOL, _POOL_SIZE
    if _POOL is None or workers > _POOL_SIZE:
        if _POOL is not None:
            _POOL.shutdown(wait=False)
        else:
            atexit.register(lambda: _POOL is not None and _POOL.shutdown(wait=False))
        _POOL, _POOL_SIZE = ThreadPoolExecutor(workers, thread_name_prefix="surface"), workers
    return _POOL


def default_workers() -> int:
    """Threads for surface extraction: the usable cores, at most 4 (memory-bound beyond)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


@dataclasses.dataclass(frozen=True)
class SurfaceMap:
    """The surface seen in one C-scan, on the A-scan grid."""

    depth_mm: FloatArray
    """(nx, ny) z of the surface in the ``oct`` frame (mm, sub-voxel), NaN where nothing."""
    intensity: npt.NDArray[np.uint16]
    """(nx, ny) the largest sample of the detected run (0 where nothing)."""
    k_index: npt.NDArray[np.int32]
    """(nx, ny) index of the first sample of the detection, -1 where nothing."""
    voxel_size_um: tuple[float, float, float]
    """Voxel pitch (x, y, z) of the volume, µm."""
    n_depth: int
    """nz: samples per A-scan."""
    threshold: int | None = None
    """The threshold the surface was detected with (from the noise floor, or as given)."""
    rejected: npt.NDArray[np.bool_] | None = None
    """(nx, ny) A-scans that crossed the threshold but were rejected as a specular artefact
    (a saturated surface peak or a vertical streak): no surface point there."""

    @property
    def shape(self) -> tuple[int, int]:
        nx, ny = self.depth_mm.shape
        return (nx, ny)

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Where the A-scan hit something."""
        return self.k_index >= 0

    def xy_mm(self) -> tuple[FloatArray, FloatArray]:
        """(nx,) and (ny,) x and y of the A-scan centres (mm): voxel i spans [i, i+1)·pitch."""
        nx, ny = self.shape
        return (
            (np.arange(nx) + 0.5) * (self.voxel_size_um[0] / 1000.0),
            (np.arange(ny) + 0.5) * (self.voxel_size_um[1] / 1000.0),
        )

    def points(self, mask: npt.NDArray[np.bool_] | None = None) -> tuple[FloatArray, IntArray]:
        """(n, 3) surface points in mm in the ``oct`` frame and their (n, 2) (i, j) indices,
        for the valid A-scans (within ``mask`` if given), in row-major (i, j) order."""
        x, y = self.xy_mm()
        if segmentation_fast.available and DEFAULT_IMPLEMENTATION == "fast":
            # One pass instead of argwhere's and the gathers' (the same points, in order).
            m = np.ones(self.shape, np.bool_) if mask is None else np.asarray(mask, np.bool_)
            k = np.ascontiguousarray(self.k_index)
            depth = np.ascontiguousarray(self.depth_mm, dtype=np.float64)
            m = np.ascontiguousarray(m)
            n = segmentation_fast.count_points(m, k)
            pts = np.empty((n, 3), np.float64)
            ij = np.empty((n, 2), np.intp)
            segmentation_fast.mask_points(m, k, depth, x, y, pts, ij)
            return pts, ij
        sel = self.valid if mask is None else (mask & self.valid)
        ij = np.argwhere(sel)
        pts = np.column_stack([x[ij[:, 0]], y[ij[:, 1]], self.depth_mm[ij[:, 0], ij[:, 1]]])
        return pts, ij


@dataclasses.dataclass(frozen=True)
class NoiseFloor:
    """The background's byte distribution in one volume."""

    mode: float
    """The most frequent background byte (the noise's mode: its mean intensity, in dB)."""
    spread: float
    """The mode minus the median of the samples below it: the noise's lower half only, which
    no surface or bulk signal reaches (signal combines with noise upwards)."""


#: Samples of the noise floor's histogram: whole A-scans, every k-th, ~0.5 M samples (512
#: A-scans of a full volume, ~1 ms). Fewer jitter its mode: with 512 A-scans of the quarter
#: preset's 256 samples, the threshold moved 5 bytes between two scans of a still sample.
_NOISE_SAMPLES = 1 << 19


def noise_floor(volume_data: npt.NDArray[np.integer]) -> NoiseFloor:
    """Mode and lower spread of a (nx, ny, nz) volume's samples, from a regular subsample of
    its A-scans (most samples are background: above the surface and below the bulk's decay).
    The histogram is smoothed over 5 levels so that byte quantisation cannot pick the mode,
    and its clipped end levels (0 and the top) are left out of the mode's search."""
    data = np.asarray(volume_data)
    flat = data.reshape(-1, data.shape[-1])
    n_ascans = max(1, _NOISE_SAMPLES // max(data.shape[-1], 1))
    sub = flat[:: max(1, len(flat) // n_ascans)].ravel()
    if sub.dtype != np.uint8:
        sub = sub.astype(np.int64)
    counts = np.bincount(sub).astype(np.float64)
    # The clipped ends (the log compression's floor, saturation) are no mode: zero them.
    ends = counts.copy()
    ends[0] = ends[-1] = 0.0
    smooth = np.convolve(ends, np.ones(5) / 5.0, mode="same")
    m = int(np.argmax(smooth))
    if m == 0 or counts[:m].sum() <= 0:
        return NoiseFloor(mode=float(m), spread=1.0)
    # Sub-level estimates, so that the threshold does not jump a whole spread's rounding
    # from one volume to the next: the smoothed peak's parabola, the median interpolated.
    mode = float(m)
    if 0 < m < len(smooth) - 1:
        a, b, c = smooth[m - 1], smooth[m], smooth[m + 1]
        if a - 2 * b + c < 0:
            mode += 0.5 * (a - c) / (a - 2 * b + c)
    below = np.cumsum(counts[:m])
    half = below[-1] / 2.0
    j = int(np.searchsorted(below, half))  # level j holds the median of the samples below
    prev = below[j - 1] if j > 0 else 0.0
    median_below = j - 0.5 + (half - prev) / max(counts[j], 1e-300)
    return NoiseFloor(mode=mode, spread=max(mode - median_below, 1.0))


def noise_threshold(
    volume_data: npt.NDArray[np.integer], *, k: float, minimum: int = 1
) -> tuple[int, NoiseFloor]:
    """The surface threshold ``mode + k · spread`` of the volume's noise floor (at least
    ``minimum``, at most the dtype's top minus 2), and that floor."""
    floor = noise_floor(volume_data)
    top = int(np.iinfo(np.asarray(volume_data).dtype).max) - 2
    return int(min(max(round(floor.mode + k * floor.spread), minimum), top)), floor


def extract_surface(
    volume_data: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    voxel_size_um: tuple[float, float, float],
    *,
    threshold: int,
    run_length: int = 3,
    strong_threshold: int | None = None,
    workers: int | None = None,
    saturation_level: int | None = None,
    saturated_samples: int = 0,
    streak_fraction: float | None = None,
    depth: DepthMode = "crossing",
    peak_reach_um: float = 12.0,
    clipped_depth: bool = False,
    implementation: Implementation | None = None,
) -> SurfaceMap:
    """First surface along each A-scan of a (nx, ny, nz) volume.

    A detection at sample k: samples k .. k + run_length - 1 all exceed ``threshold``, or
    sample k exceeds ``strong_threshold``. The depth is the threshold crossing, interpolated
    linearly between the centres of samples k - 1 and k (sample k's centre is (k + 0.5)·dz);
    a detection at k = 0 (the surface at or above the top of the depth range) gets z = 0.

    Specular artefacts (none rejected by default): ``saturated_samples`` > 0 rejects an
    A-scan with at least that many samples at or above ``saturation_level`` (default: the
    dtype's top) among the first ``_PEAK_WINDOW`` from its detection (a clipped surface
    peak); ``streak_fraction`` rejects one with more than that share of all its samples
    above the threshold (a full-depth vertical streak).

    ``depth="peak"``: the depth is the surface peak's instead, the first local maximum
    within ``peak_reach_um`` of the detection (the rise of the brightest surface from the
    threshold to its peak: ~4 sigma of the axial PSF and voxel), refined by a parabola
    through the peak and its neighbours in the log-compressed bytes (a Gaussian PSF is a
    parabola in dB, so the vertex is its centre); a clipped peak's depth is the centre of
    its run of top values. Unlike the crossing, it does not move with the surface's
    brightness (speckle, focus, incidence, session level) nor with the threshold.

    ``clipped_depth``: an A-scan rejected as saturated or streaked keeps a surface point where
    a run of at least ``max(saturated_samples, 2)`` top-valued samples marks its clipped
    surface peak (depth: the run's centre; the streak above it is not taken for a surface).

    ``implementation``: ``fast`` (one pass per A-scan, ``surface_fast``) or ``plain`` (numpy,
    its test oracle): the same surface; default ``DEFAULT_IMPLEMENTATION``."""
    data = np.asarray(volume_data)
    if data.ndim != 3:
        raise ValueError(f"a volume is (nx, ny, nz), got shape {data.shape}")
    if run_length < 1:
        raise ValueError(f"run_length must be >= 1, got {run_length}")
    if strong_threshold is not None and strong_threshold <= threshold:
        raise ValueError("strong_threshold must exceed threshold")
    impl = DEFAULT_IMPLEMENTATION if implementation is None else implementation
    if impl not in ("fast", "plain"):
        raise ValueError(f"unknown implementation {impl!r}; choose 'fast' or 'plain'")
    if impl == "fast" and not surface_fast.available:
        impl = "plain"
    nx, ny, nz = data.shape
    flat = np.ascontiguousarray(data).reshape(nx * ny, nz)
    sat_level = int(np.iinfo(flat.dtype).max) if saturation_level is None else saturation_level
    probes = np.unique(np.linspace(0, nz - 1, _STREAK_PROBES).round().astype(np.intp))
    reach = max(1, min(_PEAK_WINDOW - 2, math.ceil(peak_reach_um / voxel_size_um[2])))
    rows = max(1, _CHUNK_VOXELS // nz)
    if impl == "fast":
        nw = max(1, min(workers or default_workers(), nx * ny))
        k_out, pos_out, peak_out, rejected = surface_fast.detect(
            flat,
            threshold=threshold,
            run_length=run_length,
            strong_threshold=strong_threshold,
            top=sat_level,
            saturated_samples=saturated_samples,
            probes=probes,
            streak_fraction=streak_fraction,
            peak=depth == "peak",
            reach=reach,
            window=_PEAK_WINDOW,
            clipped_min_run=max(saturated_samples, 2) if clipped_depth else 0,
            chunk_rows=rows,
            workers=nw,
            pool=_pool(nw) if nw > 1 else None,
            dz_mm=voxel_size_um[2] / 1000.0,
        )
        depth = pos_out  # in mm already, NaN where nothing
    else:
        k_out, pos_out, peak_out, rejected = _extract_plain(
            flat,
            threshold=threshold,
            run_length=run_length,
            strong_threshold=strong_threshold,
            workers=workers,
            sat_level=sat_level,
            saturated_samples=saturated_samples,
            streak_fraction=streak_fraction,
            peak=depth == "peak",
            reach=reach,
            clipped_depth=clipped_depth,
            probes=probes,
            rows=rows,
        )
        # Not np.where(k >= 0, pos * dz, nan): with two fresh 1.4 MB arrays alive at once,
        # glibc hands the memory back and takes it again, page by page (2.3 ms here, under a
        # virtual machine's page faults, against 0.1 ms for the same values in place).
        depth = pos_out * (voxel_size_um[2] / 1000.0)
        np.copyto(depth, np.nan, where=k_out < 0)
    return SurfaceMap(
        depth_mm=depth.reshape(nx, ny),
        intensity=peak_out.reshape(nx, ny),
        k_index=k_out.reshape(nx, ny),
        voxel_size_um=(float(voxel_size_um[0]), float(voxel_size_um[1]), float(voxel_size_um[2])),
        n_depth=nz,
        threshold=int(threshold),
        rejected=rejected.reshape(nx, ny),
    )


def _extract_plain(
    flat: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    *,
    threshold: int,
    run_length: int,
    strong_threshold: int | None,
    workers: int | None,
    sat_level: int,
    saturated_samples: int,
    streak_fraction: float | None,
    peak: bool,
    reach: int,
    clipped_depth: bool,
    probes: IntArray,
    rows: int,
) -> tuple[npt.NDArray[np.int32], FloatArray, npt.NDArray[np.uint16], npt.NDArray[np.bool_]]:
    """The plain (numpy) implementation, the fast kernel's oracle: per A-scan of ``flat``
    (n, nz) the detection's first sample (-1: none), its position (voxels), its peak, and
    whether it was rejected as a specular artefact."""
    n, nz = flat.shape
    # Per A-scan: the first sample above the threshold and a window of samples around it
    # (k-1 .. k+run-1), gathered while the chunk is in cache; the rest is vectorised after.
    k_first = np.empty(n, np.intp)
    window = np.empty((n, run_length + 1), flat.dtype)
    n_saturated = np.zeros(n, np.intp) if saturated_samples > 0 else None
    n_above = np.zeros(n, np.intp) if streak_fraction is not None else None
    # One gather per chunk: the run's window and, for the saturation test, the samples the
    # clipped peak may occupy (it follows the onset within a few samples: the PSF's rise).
    width = max(run_length, _PEAK_WINDOW if (n_saturated is not None or peak) else 0)
    # The peak's window (samples k-1 .. k+_PEAK_WINDOW-1), kept from the same gather.
    peak_window = np.empty((n, _PEAK_WINDOW + 1), flat.dtype) if peak else None
    offsets = np.arange(-1, width)
    peak_offsets = np.arange(_PEAK_WINDOW)
    starts = list(range(0, n, rows))

    def job(first: int, step: int) -> None:
        buf = np.empty((rows, nz), np.bool_)
        for s in starts[first::step]:
            e = min(s + rows, n)
            block = flat[s:e]
            above = buf[: e - s]
            np.greater(block, threshold, out=above)
            k = above.argmax(axis=1)
            k_first[s:e] = k
            idx = (np.arange(e - s) * nz + k)[:, None] + offsets
            wide = block.reshape(-1).take(idx, mode="clip")
            window[s:e] = wide[:, : run_length + 1]
            if peak_window is not None:
                peak_window[s:e] = wide[:, : _PEAK_WINDOW + 1]
            if n_above is not None:  # a streak's share, from _STREAK_PROBES depths
                n_above[s:e] = above.take(probes, axis=1).view(np.uint8).sum(axis=1, dtype=np.uint8)
            if n_saturated is not None:  # samples past the A-scan's end are the next one's
                inside = (k[:, None] + peak_offsets) < nz
                clipped = (wide[:, 1 : _PEAK_WINDOW + 1] >= sat_level) & inside
                n_saturated[s:e] = clipped.view(np.uint8).sum(axis=1, dtype=np.uint8)

    nw = min(workers or default_workers(), len(starts))
    if nw <= 1:
        job(0, 1)
    else:
        for f in [_pool(nw).submit(job, w, nw) for w in range(nw)]:
            f.result()
    k_candidate = k_first.copy()  # _detect moves the retried A-scans' k
    k_out, pos_out, peak_out = _detect(
        flat, k_first, window, threshold=threshold, run=run_length, strong=strong_threshold
    )
    if peak_window is not None:
        moved = np.flatnonzero((k_out >= 0) & (k_out != k_candidate))
        if moved.size:  # retried A-scans: their peak window from their final detection
            peak_window[moved] = _gather(flat, moved, k_out[moved], _PEAK_WINDOW)
        pos_out = np.where(
            k_out > 0,
            _peak_position(peak_window, k_out, top=sat_level, reach=reach),
            pos_out,
        )
    rejected = np.zeros(n, np.bool_)
    if n_saturated is not None:
        # Counted from the first candidate; a retried A-scan's detection lies deeper, where
        # an isolated bright voxel above a saturated peak changes nothing of its verdict.
        rejected |= n_saturated >= saturated_samples
    if n_above is not None:
        rejected |= n_above > streak_fraction * len(probes)
    rejected &= k_out >= 0
    k_out[rejected] = -1
    peak_out[rejected] = 0
    if clipped_depth and rejected.any():
        rej = np.flatnonzero(rejected)
        k_clip, pos_clip = _clipped_peak(
            flat[rej], top=sat_level, min_run=max(saturated_samples, 2)
        )
        got = k_clip >= 0
        rej = rej[got]
        k_out[rej], pos_out[rej] = k_clip[got], pos_clip[got]
        peak_out[rej] = sat_level
        rejected[rej] = False
    return k_out, pos_out, peak_out, rejected


def _gather(
    flat: npt.NDArray[np.integer], rows: IntArray, k: IntArray, width: int
) -> npt.NDArray[np.integer]:
    """Samples k-1 .. k+width-1 of A-scans ``rows`` (zero outside the A-scan)."""
    nz = flat.shape[1]
    pos = k[:, None] + np.arange(-1, width)
    out = flat[rows[:, None], np.clip(pos, 0, nz - 1)]
    return np.where((pos >= 0) & (pos < nz), out, 0)


def _peak_position(
    window: npt.NDArray[np.integer], k: IntArray, *, top: int, reach: int
) -> FloatArray:
    """Sub-voxel position (voxels; voxel m spans [m, m+1)) of the surface peak of each
    A-scan from its window of samples k-1 .. k+W-1: the first local maximum among
    k .. k+reach, refined by the parabola through it and its neighbours (in log-compressed
    bytes, where a Gaussian is a parabola), or, when it is clipped at ``top``, the centre
    of its run."""
    w = window.astype(np.float64)
    n, width = w.shape
    r = np.arange(n)
    # The first local maximum within ``reach`` samples of the detection (index j in the
    # window: sample k + j - 1): deeper maxima are the bulk's speckle under a dim surface.
    last = min(reach + 1, width - 2)
    is_max = w[:, 1 : last + 1] >= w[:, 2 : last + 2]
    j = np.where(is_max.any(axis=1), is_max.argmax(axis=1) + 1, last)
    if (w[:, 1:] >= top).any():  # a clipped peak: its run's first sample wherever it starts
        at_top = w[:, 1:] >= top
        j = np.where(at_top.any(axis=1), at_top.argmax(axis=1) + 1, j)
    a = w[r, j - 1]
    b = w[r, j]
    c = np.where(j + 1 < width, w[r, np.minimum(j + 1, width - 1)], b)
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0.0, 0.5 * (a - c) / den, 0.0)
    pos = (k + j - 1) + 0.5 + np.clip(delta, -0.5, 0.5)
    # A clipped peak: the centre of its run of top values (the parabola sees a plateau).
    run = np.zeros(n, np.intp)
    alive = b >= top
    for d in range(width - 1):
        col = np.minimum(j + d, width - 1)
        alive &= (w[r, col] >= top) & (j + d < width)
        run += alive
    clipped = run >= 2
    return np.where(clipped, (k + j - 1) + run / 2.0, pos)


def _clipped_peak(
    rows: npt.NDArray[np.integer], *, top: int, min_run: int
) -> tuple[IntArray, FloatArray]:
    """Per A-scan (rows (m, nz)): the first run of at least ``min_run`` samples at ``top``
    (a clipped surface peak): its first sample (-1: none) and its centre (voxels)."""
    m, nz = rows.shape
    at_top = rows >= top
    if m == 0 or nz < min_run:
        return np.full(m, -1, np.intp), np.zeros(m)
    run = at_top[:, : nz - min_run + 1].copy()
    for d in range(1, min_run):
        run &= at_top[:, d : d + nz - min_run + 1]
    first = run.argmax(axis=1)
    found = run[np.arange(m), first]
    length = np.zeros(m, np.intp)
    alive = found.copy()
    for d in range(_PEAK_WINDOW):
        idx = np.minimum(first + d, nz - 1)
        alive &= at_top[np.arange(m), idx] & (first + d < nz)
        length += alive
    return np.where(found, first, -1), first + length / 2.0


def _detections(
    block: npt.NDArray[np.integer], above: npt.NDArray[np.bool_], run: int, strong: int | None
) -> npt.NDArray[np.bool_]:
    """Full detection mask of a few A-scans: a run of ``run`` samples above, or one strong."""
    nz = block.shape[1]
    det = np.zeros_like(above)
    m = nz - run + 1
    if m > 0:
        det[:, :m] = above[:, :m]
        for d in range(1, run):
            det[:, :m] &= above[:, d : d + m]
    if strong is not None:
        det |= block > strong
    return det


def _clean_edges(k: IntArray, window: npt.NDArray[np.integer], nz: int) -> None:
    """Zero the window's samples that fall outside their A-scan (k = 0 or near the end:
    the chunk-wide gather read the neighbouring A-scans there), in place."""
    run = window.shape[1] - 1
    edge = np.flatnonzero((k == 0) | (k > nz - run))
    if edge.size:
        pos = k[edge, None] + np.arange(-1, run)
        window[edge] = np.where((pos >= 0) & (pos < nz), window[edge], 0)


def _detect(
    flat: npt.NDArray[np.integer],
    k: IntArray,
    window: npt.NDArray[np.integer],
    *,
    threshold: int,
    run: int,
    strong: int | None,
) -> tuple[npt.NDArray[np.int32], FloatArray, npt.NDArray[np.uint16]]:
    """From each A-scan's first sample above the threshold (k) and the window around it
    (samples k-1 .. k+run-1): the detection's first sample (-1: none), its sub-voxel
    position (voxels), its peak."""
    nz = flat.shape[1]
    _clean_edges(k, window, nz)
    w = window
    hit = w[:, 1] > threshold
    # A detection can't start before the first candidate: test the run there only.
    ok = w[:, 1:].min(axis=1) > threshold
    if strong is not None:
        ok |= w[:, 1] > strong
    retry = np.flatnonzero(hit & ~ok)
    if retry.size:  # the candidate was an isolated bright sample: the full test, on these only
        block = flat[retry]
        det = _detections(block, block > threshold, run, strong)
        k2 = det.argmax(axis=1)
        r = np.arange(retry.size)
        ok[retry] = det[r, k2]
        k[retry] = k2
        w2 = block[r[:, None], np.clip(k2[:, None] + np.arange(-1, run), 0, nz - 1)]
        _clean_edges(k2, w2, nz)
        w[retry] = w2
    v0, v1 = w[:, 0].astype(np.float64), w[:, 1].astype(np.float64)
    # The crossing of threshold + 0.5 (integer samples: "> t" is ">= t + 1"), between the
    # centres of samples k-1 and k, (k - 0.5) and (k + 0.5).
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.clip((threshold + 0.5 - v0) / (v1 - v0), 0.0, 1.0)
    pos = np.where(k > 0, k - 0.5 + np.nan_to_num(frac, nan=1.0), 0.0)
    peak = np.where(ok, w[:, 1:].max(axis=1), 0).astype(np.uint16)
    return np.where(ok, k, -1).astype(np.int32), pos, peak
