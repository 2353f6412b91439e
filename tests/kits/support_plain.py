"""The plain shared support of ``pca`` (``estimation.pca_support`` as it was before issue 27
prepared the reference's half once and cropped the grid work to the clouds): the test oracle
of ``shared_support_pose``, kept as written then. Its steps are the module docstring's there."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from server.estimation.pca_support import SupportParams
from server.geometry.pca import pca_frame
from server.geometry.transforms import FloatArray, apply_T, invert_T, make_T

BoolArray = npt.NDArray[np.bool_]


@dataclasses.dataclass(frozen=True)
class _Grid:
    lo_mm: FloatArray
    pitch_mm: float
    shape: tuple[int, int]

    def cells(self, points_mm: FloatArray) -> tuple[npt.NDArray[np.intp], BoolArray]:
        ij = np.floor((points_mm[:, :2] - self.lo_mm) / self.pitch_mm).astype(np.intp)
        ok = (ij >= 0).all(axis=1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        return ij, ok

    def footprint(self, points_mm: FloatArray) -> BoolArray:
        ij, ok = self.cells(points_mm)
        mask = np.zeros(self.shape, dtype=bool)
        mask[ij[ok, 0], ij[ok, 1]] = True
        return mask

    def weights(
        self, points_mm: FloatArray, depth: FloatArray, params: SupportParams
    ) -> FloatArray:
        """Each point's weight: its depth inside the footprints (A-scans, interpolated at
        where it lies), half an A-scan in at the edge, tapered to 1."""
        u = (points_mm[:, :2] - self.lo_mm) / self.pitch_mm - 0.5  # cell centres at integers
        d = ndimage.map_coordinates(depth, [u[:, 0], u[:, 1]], order=1, mode="constant")
        return np.asarray(np.clip((d - 0.5) / params.taper_pitches, 0.0, 1.0))

    def within(self, points_mm: FloatArray, mask: BoolArray) -> BoolArray:
        ij, ok = self.cells(points_mm)
        out = np.zeros(len(points_mm), dtype=bool)
        out[ok] = mask[ij[ok, 0], ij[ok, 1]]
        return out


def shared_support_pose(
    reference_points_mm: npt.ArrayLike,
    T_ref: npt.ArrayLike,
    points_mm: npt.ArrayLike,
    T_start: npt.ArrayLike,
    *,
    pitch_mm: float,
    params: SupportParams = SupportParams(),
) -> FloatArray:
    """The pose of ``points_mm`` from the PCA frames of the part it shares with the reference
    cloud (module docstring): ``T_ref`` the reference's pose (its full cloud's PCA frame),
    ``T_start`` the current cloud's (its full frame, signed), ``pitch_mm`` the scan's lateral
    pitch. ``T_start`` where the clouds, laid by it, share too little."""
    R = np.asarray(reference_points_mm, dtype=np.float64)
    P = np.asarray(points_mm, dtype=np.float64)
    T_r = np.asarray(T_ref, dtype=np.float64)
    T = np.asarray(T_start, dtype=np.float64)
    if pitch_mm <= 0.0 or not np.all(np.isfinite(T)) or len(R) < 8 or len(P) < 8:
        return T
    margin = 1.0  # mm: room for the current cloud laid off the reference's extent
    # A grid whose cells have the reference's A-scans at their centres (not on their edges,
    # where rounding would scatter a row of them over two cells).
    lo = R[:, :2].min(axis=0) - margin - 0.5 * pitch_mm
    shape = np.ceil((R[:, :2].max(axis=0) + margin - lo) / pitch_mm).astype(int) + 1
    grid = _Grid(lo, pitch_mm, (int(shape[0]), int(shape[1])))
    ref_mask = grid.footprint(R)
    ref_near = ndimage.binary_dilation(ref_mask, iterations=params.trim_pitches)
    kept: tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]] | None = None
    for _ in range(params.trim_rounds):  # 1: the parts only one cloud has left out
        laid = apply_T(T_r @ invert_T(T), P)
        cur_near = ndimage.binary_dilation(grid.footprint(laid), iterations=params.trim_pitches)
        in_ref, in_cur = grid.within(R, cur_near), grid.within(laid, ref_near)
        if min(in_ref.mean(), in_cur.mean()) < params.min_share:
            return np.asarray(T_start, dtype=np.float64)
        if kept is not None and np.array_equal(kept[0], in_ref) and np.array_equal(kept[1], in_cur):
            break  # the same parts: the same frames
        kept = in_ref, in_cur
        T = _carried(R[in_ref], P[in_cur], T_r, T, None, None)
    ref_depth = ndimage.distance_transform_edt(ndimage.binary_closing(ref_mask))
    for _ in range(params.shared_rounds):  # 2: both weighted by how far inside both they lie
        laid = apply_T(T_r @ invert_T(T), P)
        depth = np.minimum(
            ref_depth, ndimage.distance_transform_edt(ndimage.binary_closing(grid.footprint(laid)))
        )
        w_ref, w_cur = grid.weights(R, depth, params), grid.weights(laid, depth, params)
        if min(np.mean(w_ref > 0), np.mean(w_cur > 0)) < params.min_share:
            return np.asarray(T_start, dtype=np.float64)
        T = _carried(R, P, T_r, T, w_ref, w_cur)
    return T


def _carried(
    R: FloatArray,
    P: FloatArray,
    T_ref: FloatArray,
    T: FloatArray,
    w_ref: FloatArray | None,
    w_cur: FloatArray | None,
) -> FloatArray:
    """The current (weighted) cloud's frame carried onto the reference's: F_cur · F_ref⁻¹ ·
    T_ref, each frame's axes signed as the reference's (and as the estimate ``T`` expects)."""
    F_ref = _frame(R, w_ref, T_ref[:3, :3])
    F_cur = _frame(P, w_cur, (T @ invert_T(T_ref) @ F_ref)[:3, :3])
    return np.asarray(F_cur @ invert_T(F_ref) @ T_ref)


def _frame(P: FloatArray, w: FloatArray | None, R_sign: FloatArray) -> FloatArray:
    """The PCA frame (eqs. 1-8) of ``P``, its moments weighted by ``w``, signed closest to
    ``R_sign``."""
    if w is None:
        return pca_frame(P, R_reference=R_sign, min_skewness=math.inf).T_oct_sample
    c = (w[:, None] * P).sum(axis=0) / w.sum()
    Q = P - c
    _, V = np.linalg.eigh((Q * w[:, None]).T @ Q / w.sum())
    V = V[:, ::-1].copy()
    for k in range(2):
        if V[:, k] @ R_sign[:, k] < 0:
            V[:, k] *= -1.0
    V[:, 2] = np.cross(V[:, 0], V[:, 1])
    return make_T(V, c)
