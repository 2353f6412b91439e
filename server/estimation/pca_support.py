"""The ``pca`` method's frames on the support the reference and the current cloud share.

The paper's pose is the PCA frame of the segmented surface cloud. Between the reference's
session and a put-back's, the same material at the same pose segments differently: the
session's levels move the detection threshold 10-15 dB against the sample's return, so the
rim of steep sides grows or shrinks by an A-scan, thin parts (legs) come and go, a degraded
sample lost material, a put-back far from the reference is cut by the field elsewhere. Each
moves the centroid and turns the axes: measured on the paper's trials at ``rig`` (half
preset), the sample exactly at its reference pose, 0.2-2° and up to 50 µm (8° for the
degraded fly), while the frames of the part both clouds cover agree to 0.01-0.09° and 1 µm.

So both frames are taken of the shared part, found by laying the current cloud on the
reference by the current estimate (the reference's frame times the current frame's inverse;
the lateral footprints on the scan's grid in the reference's frame):

1. **Trim** (``trim_pitches``): each cloud's points farther than a few pitches from the other
   cloud's footprint are left out (parts only one of them has); three rounds.
2. **Shared** (``taper_pitches``): every point weighted by how far inside both footprints it
   lies, from 0 at either edge (the rim, which one session may see and the other not) to 1 a
   few A-scans in; two rounds. Smoothly: hard edges flip whole rows in and out as the
   estimate moves by a fraction of a pitch, and the frame jittered with them in the loop
   (the demo's paper trials: 2 of 10 converged falsely, 4 failed noisier than 1°).

The pose is the current subset's frame carried onto the reference's own (F_cur_sub ·
F_ref_sub⁻¹ · ``T_ref``), still the paper's PCA frames, of the same material. Within a
shared support a cloud's lateral position and turn about the view are the support's own, so
the second stage keeps those of the first (the outline, trimmed); it sets the tilts and the
depth, which the rim had moved most.

Measured, ``demo --trials paper --method pca --strategy paper`` (half, ``rig``; two runs):
7 and 8 of 10 ended converged or settled within the paper's 52 µm / 0.41° (its per-component
figure), 0 converged beyond 3x its tolerance, the mean true error 12-14 µm / 0.28° (the full
clouds' frames: 4/10, 30 µm / 0.64°). What is left: the degraded fly's lost rim turns the
trimmed outline by ~1° about the view, which no frame of a shared support can see; the ant,
20 A-scans wide, scatters by ±1-2° from pose to pose as its rim rows come and go.

Speed (issue 27): what depends on the reference alone (its grid, footprint, trimming mask and
depth map) is prepared once per grid pitch (``SharedSupport``, which the estimator keeps); each
round's morphology and distance transform run on the box the laid cloud covers (a ring of
empty cells about it makes them the whole grid's there); the cells by numba (``fast.support``).
The same poses to the bit as the plain code (``tests/kits/support_plain.py``, the oracle): 17.8
-> 6.7 ms CPU an estimate on the pipeline bench's full fly. Then (the eighth session) a trimming
round that keeps the same reference points keeps its frame, and the footprint's dilation and
closing and its distance transform run by numba (``fast.morphology``, ``fast.edt``: scipy's
to the bit): the ``pca`` stage 3.8 -> 3.1 ms (the fastest of 40 estimates, base and branch
alternated on the shared machine).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.estimation.fast import edt as edt_fast
from server.estimation.fast import moments as moments_fast
from server.estimation.fast import morphology as morphology_fast
from server.estimation.fast import support as support_fast
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T

BoolArray = npt.NDArray[np.bool_]


@dataclasses.dataclass(frozen=True)
class SupportParams:
    """How the shared support is found."""

    trim_pitches: int = 2
    """Stage 1: points farther than this many A-scans from the other footprint are left out."""
    trim_rounds: int = 10
    """Stage 1's rounds at most: it stops once the kept sets no longer change (each lays the
    cloud by the last round's pose). A sample that lost material needs them: the degraded
    fly, started from its full cloud's frame 7.6° off about the view, was still 2.1° off
    after 3 (the kept part of its reference still growing), 0.4° after 10."""
    taper_pitches: float = 3.0
    """Stage 2: a point's weight rises from 0 at the edge of either footprint to 1 this many
    A-scans inside both (smoothly: a hard edge flips whole rows in and out as the estimate
    moves by a fraction of a pitch, and the frame jitters with them)."""
    shared_rounds: int = 2
    min_share: float = 0.5
    """Either subset under this share of its cloud: the clouds do not overlap as laid (the
    estimate is far off): the full cloud's frame is kept."""


@dataclasses.dataclass(frozen=True)
class _Grid:
    lo_mm: FloatArray
    pitch_mm: float
    shape: tuple[int, int]

    def cells(self, points_mm: FloatArray) -> tuple[FloatArray, npt.NDArray[np.intp], BoolArray]:
        """The points' grid coordinates (cell units), their cells, and which lie on the grid."""
        g = (points_mm[:, :2] - self.lo_mm) / self.pitch_mm
        ij = np.floor(g).astype(np.intp)
        ok = (ij >= 0).all(axis=1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        return g, ij, ok


@dataclasses.dataclass(frozen=True)
class SupportReference:
    """What the shared support takes of the reference cloud alone: prepared once per
    reference and pitch (``prepare``; the estimator keeps it), not on every estimate."""

    points_mm: FloatArray
    """The reference cloud (n, 3) it was prepared of."""
    pitch_mm: float
    params: SupportParams
    grid: _Grid
    """Cells with the reference's A-scans at their centres, 1 mm beyond its extent."""
    flat: npt.NDArray[np.intp]
    """The reference points' cells (flat indices) where ``inside``."""
    inside: BoolArray
    near: BoolArray
    """Its footprint dilated by ``trim_pitches``."""
    depth: FloatArray
    """How far inside its (closed) footprint each cell lies (A-scans)."""
    coords: FloatArray
    """(2, n) the reference points on the grid, cell centres at integers (its weights')."""

    @classmethod
    def prepare(
        cls, points_mm: FloatArray, *, pitch_mm: float, params: SupportParams
    ) -> SupportReference:
        R = points_mm
        margin = 1.0  # mm: room for the current cloud laid off the reference's extent
        # A grid whose cells have the reference's A-scans at their centres (not on their
        # edges, where rounding would scatter a row of them over two cells).
        lo = R[:, :2].min(axis=0) - margin - 0.5 * pitch_mm
        shape = np.ceil((R[:, :2].max(axis=0) + margin - lo) / pitch_mm).astype(int) + 1
        grid = _Grid(lo, pitch_mm, (int(shape[0]), int(shape[1])))
        g, ij, ok = grid.cells(R)
        mask = np.zeros(grid.shape, dtype=bool)
        mask[ij[ok, 0], ij[ok, 1]] = True
        u = g - 0.5  # cell centres at integers
        return cls(
            points_mm=R,
            pitch_mm=pitch_mm,
            params=params,
            grid=grid,
            flat=ij[ok, 0] * grid.shape[1] + ij[ok, 1],
            inside=ok,
            near=ndimage.binary_dilation(mask, iterations=params.trim_pitches),
            depth=ndimage.distance_transform_edt(ndimage.binary_closing(mask)),
            coords=np.array([u[:, 0], u[:, 1]]),
        )

    def fits(self, points_mm: FloatArray, *, pitch_mm: float, params: SupportParams) -> bool:
        """Whether it was prepared of this cloud, pitch and parameters."""
        same = points_mm is self.points_mm or np.array_equal(points_mm, self.points_mm)
        return same and pitch_mm == self.pitch_mm and params == self.params

    def within(self, mask: BoolArray) -> BoolArray:
        """Which reference points lie in ``mask``'s cells (on the grid)."""
        out = np.zeros(len(self.points_mm), dtype=bool)
        out[self.inside] = mask.reshape(-1)[self.flat]
        return out


@dataclasses.dataclass(frozen=True)
class _Laid:
    """The current cloud laid on the reference by an estimate: its cells, and the box of the
    grid they cover (the grid's work is done about it only)."""

    points_mm: FloatArray
    coords: FloatArray
    ij: npt.NDArray[np.intp]
    ok: BoolArray
    box: tuple[int, int, int, int]
    """(i0, i1, j0, j1) inclusive, of its cells on the grid; i0 > i1 where none is."""

    @classmethod
    def of(cls, grid: _Grid, points_mm: FloatArray) -> _Laid:
        if support_fast.available:
            g, ij, ok, box = support_fast.cells(points_mm, grid.lo_mm, grid.pitch_mm, grid.shape)
            return cls(points_mm, g, ij, ok, box)
        g, ij, ok = grid.cells(points_mm)
        on = ij[ok]
        if len(on) == 0:
            return cls(points_mm, g, ij, ok, (0, -1, 0, -1))
        lo, hi = on.min(axis=0), on.max(axis=0)
        return cls(points_mm, g, ij, ok, (int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])))

    @property
    def empty(self) -> bool:
        """None of it lies on the grid."""
        return self.box[0] > self.box[1]

    def footprint(self, grid: _Grid, margin: int) -> tuple[BoolArray, tuple[slice, slice]]:
        """Its footprint on its box widened by ``margin`` (within the grid), and that box. A
        dilation or closing by less than ``margin``, and the distance transform of such a
        mask (a ring of empty cells about it), are the whole grid's there, and the grid's
        are empty beyond (the clamp of a cell beyond the box to its edge is nearer)."""
        i0, i1, j0, j1 = self.box
        lo = (max(i0 - margin, 0), max(j0 - margin, 0))
        hi = (min(i1 + margin + 1, grid.shape[0]), min(j1 + margin + 1, grid.shape[1]))
        mask = np.zeros((hi[0] - lo[0], hi[1] - lo[1]), dtype=bool)
        if support_fast.available:
            support_fast.mark(self.ij, self.ok, lo[0], lo[1], mask)
        else:
            on = self.ij[self.ok]
            mask[on[:, 0] - lo[0], on[:, 1] - lo[1]] = True
        return mask, (slice(lo[0], hi[0]), slice(lo[1], hi[1]))

    def within(self, mask: BoolArray) -> BoolArray:
        """Which of its points lie in ``mask``'s cells (the whole grid's)."""
        if support_fast.available:
            return support_fast.lookup(self.ij, self.ok, mask)
        out = np.zeros(len(self.points_mm), dtype=bool)
        out[self.ok] = mask[self.ij[self.ok, 0], self.ij[self.ok, 1]]
        return out


class SharedSupport:
    """``shared_support_pose`` with the reference's half (``SupportReference``) kept between
    calls, one per grid pitch: an estimator's, whose reference stays and whose loop scans a
    few grids (coarse looks, full scans and their windows)."""

    def __init__(self) -> None:
        self._prepared: dict[float, SupportReference] = {}

    def pose(
        self,
        reference_points_mm: npt.ArrayLike,
        T_ref: npt.ArrayLike,
        points_mm: npt.ArrayLike,
        T_start: npt.ArrayLike,
        *,
        pitch_mm: float,
        params: SupportParams = SupportParams(),
    ) -> FloatArray:
        """``shared_support_pose``'s pose."""
        R = np.asarray(reference_points_mm, dtype=np.float64)
        ref = self._prepared.get(pitch_mm)
        stale = ref is None or not ref.fits(R, pitch_mm=pitch_mm, params=params)
        if stale and pitch_mm > 0.0 and len(R) >= 8:
            if len(self._prepared) >= _KEPT:
                self._prepared.clear()
            ref = self._prepared[pitch_mm] = SupportReference.prepare(
                R, pitch_mm=pitch_mm, params=params
            )
        return shared_support_pose(
            R, T_ref, points_mm, T_start, pitch_mm=pitch_mm, params=params, prepared=ref
        )


#: scipy's default structure for both (``generate_binary_structure(2, 1)``), made once: made
#: per call it was ~0.3 ms of each (issue 27).
_CROSS = ndimage.generate_binary_structure(2, 1)
#: ``SharedSupport`` keeps this many grids' preparations (the fast strategy scans 2-3 grids).
_KEPT = 4


def shared_support_pose(
    reference_points_mm: npt.ArrayLike,
    T_ref: npt.ArrayLike,
    points_mm: npt.ArrayLike,
    T_start: npt.ArrayLike,
    *,
    pitch_mm: float,
    params: SupportParams = SupportParams(),
    prepared: SupportReference | None = None,
) -> FloatArray:
    """The pose of ``points_mm`` from the PCA frames of the part it shares with the reference
    cloud (module docstring): ``T_ref`` the reference's pose (its full cloud's PCA frame),
    ``T_start`` the current cloud's (its full frame, signed), ``pitch_mm`` the scan's lateral
    pitch. ``T_start`` where the clouds, laid by it, share too little. ``prepared``: the
    reference's half (``SupportReference.prepare``), kept by the caller between estimates;
    prepared here when None or when it is of another cloud, pitch or parameters."""
    R = np.asarray(reference_points_mm, dtype=np.float64)
    P = np.asarray(points_mm, dtype=np.float64)
    T_r = np.asarray(T_ref, dtype=np.float64)
    T = np.asarray(T_start, dtype=np.float64)
    if pitch_mm <= 0.0 or not np.all(np.isfinite(T)) or len(R) < 8 or len(P) < 8:
        return T
    ref = prepared
    if ref is None or not ref.fits(R, pitch_mm=pitch_mm, params=params):
        ref = SupportReference.prepare(R, pitch_mm=pitch_mm, params=params)
    grid = ref.grid
    near = np.zeros(grid.shape, dtype=bool)
    kept: tuple[BoolArray, BoolArray] | None = None
    for _ in range(params.trim_rounds):  # 1: the parts only one cloud has left out
        laid = _Laid.of(grid, apply_T(T_r @ invert_T(T), P))
        if laid.empty:
            return np.asarray(T_start, dtype=np.float64)
        mask, box = laid.footprint(grid, params.trim_pitches + 1)
        near[:] = False
        near[box] = _dilated(mask, params.trim_pitches)
        in_ref, in_cur = ref.within(near), laid.within(ref.near)
        if min(in_ref.mean(), in_cur.mean()) < params.min_share:
            return np.asarray(T_start, dtype=np.float64)
        if kept is not None and np.array_equal(kept[0], in_ref) and np.array_equal(kept[1], in_cur):
            break  # the same parts: the same frames
        if kept is None or not np.array_equal(kept[0], in_ref):  # else the same F_ref
            F_ref = _frame(R[in_ref], None, T_r[:3, :3])
        kept = in_ref, in_cur
        T = _carried(F_ref, P[in_cur], T_r, T, None)
    cur_depth = np.zeros(grid.shape)
    for _ in range(params.shared_rounds):  # 2: both weighted by how far inside both they lie
        laid = _Laid.of(grid, apply_T(T_r @ invert_T(T), P))
        if laid.empty:
            return np.asarray(T_start, dtype=np.float64)
        mask, box = laid.footprint(grid, 3)  # the closing's 1 and a ring of empty cells
        cur_depth[:] = 0.0
        cur_depth[box] = _edt(_closed(mask))
        depth = np.minimum(ref.depth, cur_depth)
        w_ref = _weights(ref.coords, depth, params)
        u = laid.coords - 0.5
        w_cur = _weights(np.array([u[:, 0], u[:, 1]]), depth, params)
        if min(np.mean(w_ref > 0), np.mean(w_cur > 0)) < params.min_share:
            return np.asarray(T_start, dtype=np.float64)
        T = _carried(_frame(R, w_ref, T_r[:3, :3]), P, T_r, T, w_cur)
    return T


def _dilated(mask: BoolArray, iterations: int) -> BoolArray:
    """scipy's ``binary_dilation(mask, _CROSS, iterations=iterations)``, by numba where it is
    (``fast.morphology``: the same to the bit, a tenth of the time; scipy's below one, which
    it repeats until nothing changes)."""
    if morphology_fast.available and iterations >= 1:
        return morphology_fast.dilate(mask, iterations=iterations)
    return np.asarray(ndimage.binary_dilation(mask, _CROSS, iterations=iterations))


def _closed(mask: BoolArray) -> BoolArray:
    """scipy's ``binary_closing(mask, _CROSS)``, by numba where it is (as ``_dilated``)."""
    if morphology_fast.available:
        return morphology_fast.close(mask)
    return np.asarray(ndimage.binary_closing(mask, _CROSS))


def _edt(mask: BoolArray) -> FloatArray:
    """scipy's ``distance_transform_edt(mask)``, by numba where it is (``fast.edt``: the same
    to the bit, a quarter of the time; the box's ring of empty cells has one to measure to)."""
    if edt_fast.available and not mask.all():
        return edt_fast.distance_transform(mask)
    return np.asarray(ndimage.distance_transform_edt(mask), dtype=np.float64)


def _weights(coords: FloatArray, depth: FloatArray, params: SupportParams) -> FloatArray:
    """Each point's weight: its depth inside the footprints (A-scans, interpolated at where
    it lies: ``coords``, cell centres at integers), half an A-scan in at the edge, tapered."""
    d = ndimage.map_coordinates(depth, coords, order=1, mode="constant")
    return np.asarray(np.clip((d - 0.5) / params.taper_pitches, 0.0, 1.0))


def _carried(
    F_ref: FloatArray, P: FloatArray, T_ref: FloatArray, T: FloatArray, w_cur: FloatArray | None
) -> FloatArray:
    """The current (weighted) cloud's frame carried onto the reference's (``F_ref``, signed by
    ``T_ref``'s axes: ``_frame``): F_cur · F_ref⁻¹ · T_ref, the current frame's axes signed
    as the reference's (and as the estimate ``T`` expects). (The reference's frame is the
    caller's: a trimming round that keeps the same reference points keeps it.)"""
    F_cur = _frame(P, w_cur, (T @ invert_T(T_ref) @ F_ref)[:3, :3])
    return np.asarray(F_cur @ invert_T(F_ref) @ T_ref)


def _frame(P: FloatArray, w: FloatArray | None, R_sign: FloatArray) -> FloatArray:
    """The PCA frame (eqs. 1-8) of ``P``, its moments weighted by ``w``, signed closest to
    ``R_sign``: ``pca_frame``'s (to the bit) where unweighted, without its third moments,
    which a frame signed by another never reads."""
    if w is None:
        c = moments_fast.mean_rows(P)  # P.mean(axis=0)'s floats, a quarter of its time
        Q = P - c
        eigenvalues, V = np.linalg.eigh((Q.T @ Q) / (len(P) - 1))
        V = V[:, np.argsort(eigenvalues)[::-1]]
    else:
        w_sum = w.sum()
        c = moments_fast.weighted_sum_rows(P, w) / w_sum  # (w[:, None] * P).sum(axis=0)'s
        Q = P - c
        _, V = np.linalg.eigh((Q * w[:, None]).T @ Q / w_sum)
        V = V[:, ::-1].copy()
    for k in range(2):
        if V[:, k] @ R_sign[:, k] < 0:
            V[:, k] *= -1.0
    a, b = V[:, 0], V[:, 1]  # np.cross's products, in its order, without its set-up
    V[:, 2] = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    return make_T(V, c)
