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
``surface_plain``) is its test oracle: A-scans in chunks that stay in the L2 cache, one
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

import dataclasses
import math
from typing import Any, Literal, TypedDict

import numpy as np
import numpy.typing as npt

from server.estimation import surface_plain
from server.estimation.fast import histogram as histogram_fast
from server.estimation.fast import segmentation as segmentation_fast
from server.estimation.fast import surface as surface_fast
from server.estimation.threads import default_workers, shared_pool
from server.geometry.transforms import FloatArray

__all__ = [  # default_workers: the surface stage's threads, part of its interface
    "DEFAULT_IMPLEMENTATION",
    "DepthMode",
    "DetectionRule",
    "Implementation",
    "NoiseFloor",
    "SurfaceMap",
    "SurfaceSettings",
    "default_workers",
    "extract_surface",
    "noise_floor",
    "noise_threshold",
]

IntArray = npt.NDArray[np.intp]

DepthMode = Literal["crossing", "peak"]
Implementation = Literal["fast", "plain"]


class SurfaceSettings(TypedDict):
    """``extract_surface``'s keyword arguments that a sample type's parameters set."""

    threshold: int
    run_length: int
    strong_threshold: int | None
    saturated_samples: int
    streak_fraction: float | None
    depth: DepthMode
    clipped_depth: bool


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
    first_sample: int = 0
    """The first sample searched: below the zero-delay region masked off (``background``);
    a surface this close to it counts as cut off by the top of the depth range."""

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
    step = max(1, len(flat) // n_ascans)
    if _chosen(None) == "fast" and flat.dtype == np.uint8 and flat.flags.c_contiguous:
        counts = histogram_fast.row_level_counts(flat, step).astype(np.float64)  # no copy
    else:
        sub = flat[::step].ravel()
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
    _check(data, threshold=threshold, run_length=run_length, strong_threshold=strong_threshold)
    impl = _chosen(implementation)
    nx, ny, nz = data.shape
    flat = np.ascontiguousarray(data).reshape(nx * ny, nz)
    rule = DetectionRule(
        threshold=threshold,
        run_length=run_length,
        strong_threshold=strong_threshold,
        top=int(np.iinfo(flat.dtype).max) if saturation_level is None else saturation_level,
        saturated_samples=saturated_samples,
        probes=np.unique(np.linspace(0, nz - 1, _STREAK_PROBES).round().astype(np.intp)),
        streak_fraction=streak_fraction,
        peak=depth == "peak",
        reach=max(1, min(_PEAK_WINDOW - 2, math.ceil(peak_reach_um / voxel_size_um[2]))),
        clipped_min_run=max(saturated_samples, 2) if clipped_depth else 0,
        chunk_rows=max(1, _CHUNK_VOXELS // nz),
    )
    detect = _detect_fast if impl == "fast" else _detect_plain
    k, depth_mm, peak, rejected = detect(
        flat, rule, workers=workers, dz_mm=voxel_size_um[2] / 1000.0
    )
    return SurfaceMap(
        depth_mm=depth_mm.reshape(nx, ny),
        intensity=peak.reshape(nx, ny),
        k_index=k.reshape(nx, ny),
        voxel_size_um=(float(voxel_size_um[0]), float(voxel_size_um[1]), float(voxel_size_um[2])),
        n_depth=nz,
        threshold=int(threshold),
        rejected=rejected.reshape(nx, ny),
    )


@dataclasses.dataclass(frozen=True)
class DetectionRule:
    """A detection's settings as both implementations take them: ``extract_surface``'s
    arguments, resolved against the volume (its dtype, its depth)."""

    threshold: int
    """A sample above it is above the threshold."""
    run_length: int
    """Consecutive samples above the threshold that make a detection."""
    strong_threshold: int | None
    """One sample above it is a detection too (None: none is)."""
    top: int
    """The saturation level: samples at or above it are clipped."""
    saturated_samples: int
    """Clipped samples in the peak window that reject an A-scan (0: none do)."""
    probes: IntArray
    """The depths (ascending) at which a streak's share of samples above is counted."""
    streak_fraction: float | None
    """A larger share of probes above the threshold rejects an A-scan (None: none does)."""
    peak: bool
    """The depth is the surface peak's, else the threshold's crossing."""
    reach: int
    """Samples from the detection within which the peak is looked for."""
    clipped_min_run: int
    """A rejected A-scan with a run of this many top samples keeps its point (0: none)."""
    chunk_rows: int
    """A-scans per chunk of the plain implementation (whose reads the fast one mirrors)."""

    def settings(self) -> dict[str, Any]:
        """The fields as both implementations' keywords (the peak window beside them)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return fields | {"window": _PEAK_WINDOW}


Detected = tuple[npt.NDArray[np.int32], FloatArray, npt.NDArray[np.uint16], npt.NDArray[np.bool_]]
"""Per A-scan: the detection's first sample (-1: none), its depth (mm, NaN: none), its peak,
whether it was rejected as a specular artefact."""


def _check(
    data: npt.NDArray[np.generic], *, threshold: int, run_length: int, strong_threshold: int | None
) -> None:
    """ValueError unless the volume's shape and the thresholds make sense."""
    if data.ndim != 3:
        raise ValueError(f"a volume is (nx, ny, nz), got shape {data.shape}")
    if run_length < 1:
        raise ValueError(f"run_length must be >= 1, got {run_length}")
    if strong_threshold is not None and strong_threshold <= threshold:
        raise ValueError("strong_threshold must exceed threshold")


def _chosen(implementation: Implementation | None) -> Implementation:
    """The implementation that runs: the one asked for (default ``DEFAULT_IMPLEMENTATION``),
    plain where numba is missing."""
    impl = DEFAULT_IMPLEMENTATION if implementation is None else implementation
    if impl not in ("fast", "plain"):
        raise ValueError(f"unknown implementation {impl!r}; choose 'fast' or 'plain'")
    if impl == "fast" and not surface_fast.available:
        return "plain"
    return impl


def _detect_fast(
    flat: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    rule: DetectionRule,
    *,
    workers: int | None,
    dz_mm: float,
) -> Detected:
    """The detection by the numba kernel (one pass per A-scan), on the shared pool."""
    nw = max(1, min(workers or default_workers(), len(flat)))
    return surface_fast.detect(
        flat,
        **rule.settings(),
        workers=nw,
        pool=shared_pool(nw) if nw > 1 else None,
        dz_mm=dz_mm,
    )


def _detect_plain(
    flat: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    rule: DetectionRule,
    *,
    workers: int | None,
    dz_mm: float,
) -> Detected:
    """The detection by numpy (``surface_plain``, the oracle), its positions made depths."""
    k, pos, peak, rejected = surface_plain.detect(
        flat,
        **rule.settings(),
        workers=workers,
    )
    # Not np.where(k >= 0, pos * dz, nan): with two fresh 1.4 MB arrays alive at once,
    # glibc hands the memory back and takes it again, page by page (2.3 ms here, under a
    # virtual machine's page faults, against 0.1 ms for the same values in place).
    depth_mm = pos * dz_mm
    np.copyto(depth_mm, np.nan, where=k < 0)
    return k, depth_mm, peak, rejected
