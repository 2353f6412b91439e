"""The table's axial motion during the C-scan read from the platform's plate alone (issues
21, 24): the plate is flat and rigid and seen in every B-scan beside the sample, so its
depth per B-scan, beyond the plane fitted to all of them, is how far the whole view moved
along the beam while that B-scan was taken (5 ms of a 2.4 s C-scan).

Unlike the surface's B-scan-to-B-scan steps (``motion``, a sum whose noise walks) or the
residuals to the registered reference (``motion_fit``, which a registration partly absorbs
and which shares the reference's own shake), each B-scan's reading here is independent and
needs neither the sample's shape nor its pose: the median of a few hundred plate A-scans
(~0.05-0.1 µm of noise against the default vibration's 0.3 µm rms). It is taken off the
reference as well as every scan, so the reference's own shake no longer biases every
put-back that aims at it (the ant's weakly held roll: -0.06° on test 14's reference).

What no single volume tells from a tilt is kept: the offsets' linear part over the B-scans
(the plane's slope along y absorbs it). What the plate does not see: lateral motion (the
plate is flat), and a B-scan without enough plate beside the sample (a sample filling the
field, a cover or liquid hiding the plate): those are left as they are and counted in
``PlateMotion.covered``; under ``MIN_COVERED`` of the B-scans no correction at all.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.estimation import plate_swing
from server.estimation.fast import levels as levels_fast
from server.estimation.fast import plate as plate_fast
from server.estimation.implementation import segmentation_is_fast
from server.estimation.platform_plane import Plane
from server.estimation.segmentation import Segmentation
from server.estimation.surface import SurfaceMap

__all__ = ["MIN_COVERED", "PlateMotion", "read_plate_motion", "shifted", "shifted_segmentation"]

F64 = npt.NDArray[np.float64]

#: A plate A-scan lies within this of the segmentation's platform plane (mm): the motion
#: is a few µm at most, the plate's speckle ~1 µm, the sample's lowest edge 0.1 mm above.
_BAND_MM = 0.04
#: Gaps of up to this many unread B-scans are bridged.
_BRIDGE = 3
#: A-scans per B-scan read, and at most this many in all (a full scan's 450 B-scans read
#: at 100 each: ~0.02 µm a B-scan still, at half the time of 200 each).
_ROWS = 200
_MAX_READ = 45_000
#: A B-scan is read where at least this many of its A-scans see the plate.
_MIN_PLATE_ASCANS = 8
#: … and the correction is made where this share of the B-scans are read.
MIN_COVERED = 0.8
#: A plate A-scan whose residual is this far from its B-scan's median is left out (mm).
_REFINE_MM = 0.004
#: The plate's flat levels lie below this height above the segmentation's plane (mm: its
#: platform margin; a strip of tape is ~0.06 mm thick) …
_LEVELS_MM = 0.1
#: … each at least this share of the low A-scans' heights
_MIN_LEVEL_SHARE = 0.02
#: and this thick either side (mm); the heights' histogram in bins of ``_BIN_MM``.
_LEVEL_HALF_MM = 0.004
_BIN_MM = 0.002
#: The plate's plane: this many tries of three heights of a subsample of this many.
_RANSAC_TRIES = 100
_RANSAC_POINTS = 1000


@dataclasses.dataclass(frozen=True)
class PlateMotion:
    """Each B-scan's axial offset read from the plate."""

    offsets_mm: F64
    """(ny,) how much deeper than the plate's plane each B-scan lay (0 where not read)."""
    sigma_mm: F64
    """(ny,) the reading's own standard error (inf where not read)."""
    covered: float
    """Share of the B-scans read."""

    @property
    def rms_um(self) -> float:
        read = np.isfinite(self.sigma_mm)
        return float(np.sqrt(np.mean(self.offsets_mm[read] ** 2)) * 1000.0) if read.any() else 0.0


def read_plate_motion(
    surface: SurfaceMap, plane: Plane | None, *, plain: bool | None = None
) -> PlateMotion | None:
    """Each B-scan's offset from the plate's own plane: None where no plane is known or too
    few B-scans see it. The plate's flat levels (the plate itself, a strip of tape on it:
    each flat and rigid) are found from the heights above ``plane`` and each read from its
    own level; the rest (the sample's foot, dust) is left out. ``plain``: numpy's sums (the
    oracle) instead of the kernels (``fast.plate``); default: ``implementation``'s switch."""
    if plain is None:
        plain = not segmentation_is_fast()
    if plane is None:
        return None
    # ~200 A-scans of each B-scan, ~100 of a full scan's 450: their plate's depths scatter by
    # ~0.1-0.2 µm, so a B-scan's mean is read to ~0.02 µm (two readings of one full volume,
    # 100 against 200 A-scans a B-scan: 0.02 µm rms apart, 7.8 against 15-22 ms); a strip of
    # tape returns from 5-10 % of its A-scans at the half preset: all of them are read.
    rows = max(1, min(_ROWS, _MAX_READ // max(surface.shape[1], 1)))
    step = max(1, surface.shape[0] // rows)
    if plain:
        mask = np.zeros(surface.shape, np.bool_)
        mask[::step] = True
        pts, ij = surface.points(mask)
        col = ij[:, 1]
    else:  # those rows walked where they lie: the same points, not the whole grid twice
        pts, col = plate_fast.row_points(surface.k_index, surface.depth_mm, *surface.xy_mm(), step)
    if len(pts) == 0:
        return None
    h = plane.height(pts)
    low = (h > -_BAND_MM) & (h < _LEVELS_MM)
    # ``compress``, not ``pts[low]``: numpy's boolean index of a 2-D array walks it element
    # by element (0.67 against 0.08 ms for 45 000 points), the same rows either way.
    pts, col = np.compress(low, pts, axis=0), np.compress(low, col)
    ny = surface.shape[1]
    if len(pts) < MIN_COVERED * ny * _MIN_PLATE_ASCANS:  # too little plate to read
        return None
    # Deeper > 0, in depth (the plane's normal is within a few degrees of the beam).
    r = -h[low] / max(abs(float(plane.normal[2])), 0.5)
    read = _read(r, pts, col, ny, plain=plain)
    if read is None or _rms_um(read[0]) > plate_swing.SUSPECT_UM:
        # Not a still table's: one swinging beyond a level's half-thickness
        # (``plate_swing``), read from its steps (their rows only here: ~1 ms on the full grid).
        row = np.rint(pts[:, 0] / (surface.voxel_size_um[0] / 1000.0) - 0.5).astype(np.intp)
        read = plate_swing.swung(
            r,
            row // step,
            col,
            ny,
            first=read,
            read=lambda shift: _read(r - shift[col], pts, col, ny, plain=plain),
            spread_um=lambda reading: _spread_um(r, pts, col, reading, plain=plain),
            rms_um=_rms_um,
        )
    if read is None:
        return None
    offsets, sigma = read
    read_ = np.isfinite(sigma)
    offsets = _bridged(_without_linear(offsets, read_), read_)
    return PlateMotion(offsets_mm=offsets, sigma_mm=sigma, covered=float(read_.mean()))


def _read(
    r: F64, pts: F64, col: npt.NDArray[np.intp], ny: int, *, plain: bool
) -> tuple[F64, F64] | None:
    """One reading of the heights ``r`` (deeper > 0) of the plate's A-scans ``pts`` in
    B-scans ``col``: each B-scan's offset from the plate's own plane (the segmentation's may
    lean by ~10 µm across the field) and its level, and its standard error (inf: unread);
    None where under ``MIN_COVERED`` of the B-scans are read."""
    r = _flattened(r, pts, plain=plain)
    level = _levels(r, plain=plain)
    if level is None:
        return None
    on = np.isfinite(level)
    r, j = r[on] - level[on], np.compress(on, col)
    if np.mean(np.bincount(j, minlength=ny) >= _MIN_PLATE_ASCANS) < MIN_COVERED:
        return None
    offsets, sigma = _per_bscan(r, j, ny, plain=plain)
    if np.isfinite(sigma).mean() < MIN_COVERED:
        return None
    return offsets, sigma


def _spread_um(
    r: F64, pts: F64, col: npt.NDArray[np.intp], read: tuple[F64, F64], *, plain: bool
) -> float:
    """How far the plate's A-scans (heights ``r``) lie from their levels (rms, µm) once each
    B-scan is moved back by ``read``'s offset: a reading that split a swing into levels of
    its own leaves it spread over them, one that read it leaves the plate's speckle."""
    flat = _flattened(r - read[0][col], pts, plain=plain)
    level = _levels(flat, plain=plain)
    if level is None:
        return float("inf")
    on = np.isfinite(level)
    return float(np.sqrt(np.mean((flat[on] - level[on]) ** 2)) * 1000.0) if on.any() else 0.0


def _rms_um(offsets: F64, sigma: F64 | None = None) -> float:
    """The rms of the read B-scans' ``offsets`` (``sigma`` finite; None: every B-scan) less
    their linear part (µm)."""
    read = np.ones(len(offsets), np.bool_) if sigma is None else np.isfinite(sigma)
    if not read.any():
        return 0.0
    return float(np.sqrt(np.mean(_without_linear(offsets, read)[read] ** 2)) * 1000.0)


def _flattened(r: F64, pts: F64, *, plain: bool) -> F64:
    """``r`` less the plate's plane: the plane through most of the heights within
    ``_LEVEL_HALF_MM`` (a few hundred tries on a subsample: the segmentation's plane may lean by
    ~50 µm across the field, and a strip of tape 60 µm proud overlaps the plate's heights
    there), refitted by least squares to its inliers."""
    A = np.column_stack([np.ones(len(r)), pts[:, 0], pts[:, 1]])
    rng = np.random.default_rng(0)  # deterministic: the same volume, the same reading
    sub = rng.choice(len(r), size=min(len(r), _RANSAC_POINTS), replace=False)
    As, rs = A[sub], r[sub]
    tri = rng.integers(0, len(sub), size=(_RANSAC_TRIES, 3))
    M = As[tri]  # (tries, 3, 3): each try's three heights' plane, all at once
    ok = np.abs(np.linalg.det(M)) > 1e-12
    if not ok.any():
        return r
    coefs = np.linalg.solve(M[ok], rs[tri[ok]][..., None])[..., 0]
    resid = As @ coefs.T  # (points, tries), in place from here: one temporary, not three
    np.abs(np.subtract(rs[:, None], resid, out=resid), out=resid)
    inliers = np.count_nonzero(resid < _LEVEL_HALF_MM, axis=0)
    best = coefs[int(np.argmax(inliers))]
    for _ in range(2):  # least squares on the inliers (normal equations: 3 unknowns)
        if plain:
            sel = np.abs(r - A @ best) < _LEVEL_HALF_MM
            As = np.compress(sel, A, axis=0)
            best = np.linalg.solve(As.T @ As, As.T @ r[sel])
        else:
            G, v, _ = plate_fast.normal_equations(pts, r, best, _LEVEL_HALF_MM)
            best = np.linalg.solve(G, v)
    return r - A @ best


def _levels(h: F64, *, plain: bool) -> F64 | None:
    """(n,) the flat level each height belongs to (NaN: none): the histogram's peaks of at
    least ``_MIN_LEVEL_SHARE`` of the heights, each height within ``_LEVEL_HALF_MM`` of one.
    ``plain``: numpy's histogram, masks and medians (the oracle) instead of ``fast.levels``
    (0.7 -> ~0.15 ms on the full preset; the same levels to the bit)."""
    if len(h) < _MIN_PLATE_ASCANS:
        return None
    edges = np.arange(h.min(), h.max() + _BIN_MM, _BIN_MM)
    if not plain:
        counts = levels_fast.histogram(h, edges, _BIN_MM)
        out, n_done = levels_fast.assign(
            h, edges, counts, _MIN_LEVEL_SHARE * len(h), _LEVEL_HALF_MM
        )
        return out if n_done else None
    counts, _ = np.histogram(h, bins=edges)
    out = np.full(len(h), np.nan)
    done = np.zeros(len(h), np.bool_)
    for b in np.argsort(counts)[::-1]:
        if counts[b] < _MIN_LEVEL_SHARE * len(h):
            break
        centre = 0.5 * (edges[b] + edges[b + 1])
        near = ~done & (np.abs(h - centre) < _LEVEL_HALF_MM)
        if near.sum() < _MIN_LEVEL_SHARE * len(h):
            continue
        m = float(np.median(h[near]))
        near = ~done & (np.abs(h - m) < _LEVEL_HALF_MM)
        out[near], done[near] = m, True
    return out if done.any() else None


def shifted(surface: SurfaceMap, motion: PlateMotion) -> SurfaceMap:
    """``surface`` with each B-scan's depths moved back by its offset."""
    depth = surface.depth_mm - motion.offsets_mm[None, :]
    return dataclasses.replace(surface, depth_mm=depth)


def shifted_segmentation(
    seg: Segmentation, surface: SurfaceMap, motion: PlateMotion
) -> Segmentation:
    """``seg``'s points with each B-scan's depths moved back by its offset (``surface``: the
    map it was segmented from; its masks and plane stay)."""
    off = motion.offsets_mm
    points = seg.points_mm.copy()
    points[:, 2] -= off[seg.ij[:, 1]]
    detail = seg.detail_points_mm
    if detail is not None and seg.detail_mask is not None:
        # ``SurfaceMap.points``' row-major order of the valid A-scans of the mask.
        # The columns of the flat indices: the same as ``np.nonzero``'s second array, without
        # its row array (0.2 ms on the full grid).
        j = np.flatnonzero(seg.detail_mask & surface.valid) % surface.shape[1]
        detail = detail.copy()
        detail[:, 2] -= off[j]
    return dataclasses.replace(seg, points_mm=points, detail_points_mm=detail)


def _per_bscan(r: F64, j: npt.NDArray[np.intp], ny: int, *, plain: bool) -> tuple[F64, F64]:
    """(ny,) each B-scan's mean residual (twice: the second of those within ``_REFINE_MM`` of
    the first) and its standard error, inf where under ``_MIN_PLATE_ASCANS`` are left.
    ``plain``: numpy's sums over masked copies (the oracle) instead of the kernel's one pass
    a round (0.48 -> ~0.05 ms; the same sums to the bit: bincount adds in index order too)."""
    if not plain:
        n, s1, s2 = plate_fast.bscan_sums(r, j, ny, _REFINE_MM)
        return _with_sigma(s1 / np.maximum(n, 1.0), n, s2)
    keep = np.ones(len(r), np.bool_)
    for _ in range(2):
        n = np.bincount(j[keep], minlength=ny).astype(np.float64)
        s1 = np.asarray(np.bincount(j[keep], weights=r[keep], minlength=ny), np.float64)
        s2 = np.asarray(np.bincount(j[keep], weights=r[keep] ** 2, minlength=ny), np.float64)
        mean = s1 / np.maximum(n, 1.0)
        keep = np.abs(r - mean[j]) < _REFINE_MM
    return _with_sigma(mean, n, s2)


def _with_sigma(mean: F64, n: F64, s2: F64) -> tuple[F64, F64]:
    """The means where at least ``_MIN_PLATE_ASCANS`` are left (0 elsewhere) and their
    standard errors (inf elsewhere)."""
    var = np.maximum(s2 / np.maximum(n, 1.0) - mean**2, 0.0)
    sigma = np.where(n >= _MIN_PLATE_ASCANS, np.sqrt(var / np.maximum(n, 1.0)), np.inf)
    return np.where(np.isfinite(sigma), mean, 0.0), sigma


def _bridged(offsets: F64, read: npt.NDArray[np.bool_]) -> F64:
    """``offsets`` with gaps of up to ``_BRIDGE`` unread B-scans interpolated from their
    neighbours (a 10 Hz line spans ~19 B-scans a cycle); longer gaps and the ends left at 0."""
    b = np.arange(len(offsets))
    filled = np.interp(b, b[read], offsets[read])
    last = np.maximum.accumulate(np.where(read, b, -1))
    nxt = np.minimum.accumulate(np.where(read, b, len(b))[::-1])[::-1]
    short = (last >= 0) & (nxt < len(b)) & (nxt - last - 1 <= _BRIDGE)
    return np.where(read | short, filled, 0.0)


def _without_linear(offsets: F64, read: npt.NDArray[np.bool_]) -> F64:
    """The offsets less their linear part over the B-scans read (a tilt's), 0 where unread."""
    b = np.flatnonzero(read).astype(np.float64)
    A = np.column_stack([np.ones_like(b), b])
    coef, *_ = np.linalg.lstsq(A, offsets[read], rcond=None)
    out = np.zeros_like(offsets)
    out[read] = offsets[read] - A @ coef
    return out
