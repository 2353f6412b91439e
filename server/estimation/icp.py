"""ICP refinement of the pose against the reference cloud (SPEC §2.5, our addition).

Point-to-plane ICP (Open3D) with a Tukey robust kernel, coarse to fine, of the CURRENT cloud
(source) onto the REFERENCE cloud (target). That direction matters when the sample has lost
parts since the reference (the paper's test 10, the degraded fly): every current point still
has a true match in the reference, not the other way round. The reference's downsampled
cloud, its normals and a KD-tree are built once (``ReferenceModel``).

``T_ref_cur`` maps current points onto the reference; with the reference's object frame
``T_oct_sample_ref``, the current pose is ``T_oct_sample = inv(T_ref_cur) · T_oct_sample_ref``.

Accuracy (measured on ray-cast clouds of an asymmetric blob, re-sampled on the grid after
the motion): the coarse scales run on voxel-downsampled clouds, all points (small clouds
with partial overlap diverge otherwise); the finest on the current cloud at full density
(voxel averaging of the source biases the result by ~0.02°), with faces steeper than
``max_incidence_deg`` left out of both clouds (the rim, where the visible extent and the
normals differ between two scans, biases it by ~0.05°). A scale that loses every match
(divergence) is undone.

Steady-state cost (issue 11): the current cloud's normals, which only the steepness filter
uses, come from its A-scan grid (``icp_normals``, ``IcpParams.source_normals``); the finest
scale stops once periodic (``icp_run``, ``IcpParams.cycle_chunk``) and runs as a numba kernel
onto the reference indexed by its A-scan grid (``icp_fine``: Open3D's algorithm
without its KD-tree rebuilt per call and its radius search per point; Open3D stays the full
path's and a reference off a grid's).

The pose from the candidates and the global start: ``icp_pose``; the size fits after it:
``icp_size``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial import cKDTree

from server.estimation import icp_normals
from server.estimation.fast import groups, icp_fine, nearest, neighbourhood, scale_loops
from server.estimation.fast import icp_aniso as aniso_fast
from server.estimation.fast import icp_scale as icp_scale_fast
from server.estimation.fast.icp_fine import LatticeTarget
from server.estimation.fast.nearest import CellIndex
from server.estimation.icp_normals import incidence_cos
from server.estimation.icp_params import IcpParams
from server.estimation.icp_run import disagreement as disagreement
from server.estimation.icp_run import icp_scales, icp_stepped
from server.geometry.pca import pca_frame
from server.geometry.transforms import FloatArray

_reg = o3d.pipelines.registration
NORMAL_MAX_NN = 30
"""Neighbours of a normal at most (within ``IcpParams.normal_radius_mm``)."""


@dataclasses.dataclass(frozen=True)
class IcpResult:
    """One ICP registration of the current cloud onto the reference."""

    T_ref_cur: FloatArray
    """4x4: maps current points (oct frame, now) onto the reference cloud (oct frame, then)."""
    fitness: float
    """Share of the current points used with a match within the finest distance."""
    inlier_rmse_mm: float
    """RMS point-to-point distance of those matches."""
    init: str
    """Which initialisation won: "pca", "previous", "pca-tracked", "pca-flip-x", …"""
    candidates: int = 1
    """Initialisations considered."""
    candidates_run: int = 1
    """Those whose coarse scales ran (the fast path skips one that starts where an earlier
    one ended; 0: the finest scale straight from the first, in the steady state)."""
    scale_change_pct: float | None = None
    """The current sample's size against the reference, % (negative: shrunk); None without
    the scale fit."""
    scale_change_axes_pct: tuple[float, float, float] | None = None
    """The size change per axis of the reference's sample frame (e1, e2, e3), % (the
    anisotropic fit, ``icp_aniso``; None without it or where no size is measured)."""
    scale_held: str | None = None
    """Which axes' change the view cannot tell (held at the told ones'), in words."""
    surface_offset_um: float | None = None
    """How far the current surface lies beneath the reference's along its normals, µm (> 0: a
    surface layer lost); None where the view cannot tell it (``ScaleFitParams.fit_offset``)."""
    surface_offset_std_um: float | None = None
    """Its standard error, µm (the similarity fit's; None: not estimated)."""
    T_fit_ref_cur: FloatArray | None = None
    """4x4 the final fit itself (the similarity ``[[s R, t], [0, 1]]``, current → reference),
    which lays the current cloud on the reference for its change map."""
    overlap_fraction: float | None = None
    """Share of the current (flat-faced) points kept by the scale fit's trimming."""
    matched_reference_fraction: float | None = None
    """Share of the reference surface with a fitted current point within the match distance
    (a cut part, a lost leg leave theirs unmatched; so does a view still far from the
    reference's: meaningful once the sample is back in place)."""
    deformation_um: float | None = None
    """The smooth part of the final fit's residual map, µm rms (``deformation``; None: not
    read)."""


def _cloud(points_mm: npt.ArrayLike, *, voxel_mm: float) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_mm, np.float64)))
    return pc.voxel_down_sample(voxel_mm) if voxel_mm > 0 else pc


def _with_normals(pc: o3d.geometry.PointCloud, params: IcpParams) -> o3d.geometry.PointCloud:
    pc.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=params.normal_radius_mm, max_nn=NORMAL_MAX_NN)
    )
    # Towards the scanner (-z): not needed by point-to-plane, but by viewers.
    pc.orient_normals_to_align_with_direction(np.array([0.0, 0.0, -1.0]))
    return pc


def _not_steep(pc: o3d.geometry.PointCloud, params: IcpParams) -> o3d.geometry.PointCloud:
    """The points (with normals) of faces no steeper than ``max_incidence_deg``."""
    keep = _flat_enough(np.abs(np.asarray(pc.normals)[:, 2]), params)
    return pc.select_by_index(keep)  # type: ignore[arg-type]  # Open3D's stub wants a Sequence; pybind11 takes the index array


def _flat_enough(cos_z: FloatArray, params: IcpParams) -> npt.NDArray[np.intp]:
    """Indices of the points whose normal's |cos| to the z axis passes ``_not_steep``."""
    limit = math.cos(math.radians(params.max_incidence_deg))
    if np.mean(cos_z >= limit) < params.min_kept_fraction:
        limit = float(np.quantile(cos_z, 1.0 - params.min_kept_fraction))
    return np.flatnonzero(cos_z >= limit)


class ReferenceModel:
    """The reference biopsy's cloud, prepared once for ICP against it."""

    def __init__(
        self,
        points_mm: npt.ArrayLike,
        *,
        T_oct_sample: npt.ArrayLike | None = None,
        params: IcpParams | None = None,
        core_points_mm: npt.ArrayLike | None = None,
        platform_offset_um: float | None = None,
    ) -> None:
        """``points_mm``: the segmented reference cloud (oct frame); ``T_oct_sample``: its
        object frame (the stored reference pose; default: its PCA frame);
        ``core_points_mm``: its part without the thin detail (the opened cloud; default: all
        of it), whose share found again tells a changed sample (legs flicker in and out);
        ``platform_offset_um``: the reference scan's platform against the robot's prediction
        (``platform_shift``; None: not known)."""
        self.params = params or IcpParams()
        self.platform_offset_um = platform_offset_um
        self.size_per_axis = True
        """False: a size change is fitted as one scale, never per axis
        (``icp_size.with_anisotropy``): ``PoseEstimator`` sets it where the shape leaves a
        roll free (``observability``), whose held roll puts the shape's small asymmetries
        where the reference had others, which a per-axis fit reads as a strain."""
        if self.params.source_normals == "grid":
            icp_normals.warm_up()  # compiled (or loaded) here, not in the loop's first estimate
        if self.params.fast:
            icp_fine.warm_up()
            nearest.warm_up()
            icp_scale_fast.warm_up()
            aniso_fast.warm_up()
            scale_loops.warm_up()
            neighbourhood.warm_up()
            groups.warm_up()
        self.points_mm = np.asarray(points_mm, dtype=np.float64)
        if self.points_mm.ndim != 2 or self.points_mm.shape[1] != 3 or len(self.points_mm) < 4:
            raise ValueError(f"a reference cloud is (n >= 4, 3), got {self.points_mm.shape}")
        self.T_oct_sample = (
            pca_frame(self.points_mm).T_oct_sample
            if T_oct_sample is None
            else np.asarray(T_oct_sample, dtype=np.float64)
        )
        self.cloud_coarse = _with_normals(
            _cloud(self.points_mm, voxel_mm=self.params.voxel_mm), self.params
        )
        """The coarse scales' ICP target: downsampled, with normals."""
        self.cloud = _not_steep(
            _with_normals(
                _cloud(self.points_mm, voxel_mm=self.params.fine_target_voxel_mm), self.params
            ),
            self.params,
        )
        """The finest scale's target: at ``fine_target_voxel_mm`` (all points by default),
        with normals, steep faces left out."""
        self.kdtree = cKDTree(np.asarray(self.cloud_coarse.points))
        self.coarse_index: cKDTree | CellIndex = self.kdtree
        """The coarse cloud's nearest-point queries (the start residual, the scale fit): the
        fast path's cell grid (``nearest``, the same answers), else ``kdtree``."""
        if self.params.fast and nearest.available and self.params.voxel_mm > 0:
            # Columns of 0.7 voxel: measured fastest of 0.7-2 voxels (a point or so each).
            # It remembers its last queries: the motion reading, the extent and the match
            # check ask for the same cloud's matches at the same pose (``motion_fit``), and
            # the similarity fit's first matching is the anisotropic fit's (the same points
            # from the same rigid pose, within the same distance: ``icp_size.with_scale``),
            # asked after that fit's other iterations' (up to ``max_iterations`` - 1).
            remember = max(4, self.params.scale.max_iterations + 2)
            self.coarse_index = CellIndex(
                self.kdtree.data, 0.7 * self.params.voxel_mm, columns=True, remember=remember
            )
        self._coarse_normals = np.asarray(self.cloud_coarse.normals)
        self.fine_tree = cKDTree(np.asarray(self.cloud.points))
        """The finest target's KD-tree (the scale fit's correspondences)."""
        lattice = (
            LatticeTarget.of(np.asarray(self.cloud.points), np.asarray(self.cloud.normals))
            if self.params.fast
            else None
        )
        self.fine_target: o3d.geometry.PointCloud | LatticeTarget = (
            self.cloud if lattice is None else lattice
        )
        """What the finest scale registers onto: the fast path's grid-indexed copy of
        ``cloud`` (``icp_fine``), else (the full path, a reference off a grid) ``cloud``."""
        core = self.points_mm if core_points_mm is None else core_points_mm
        self.core_points_mm = np.asarray(core, dtype=np.float64)
        """The core cloud as segmented: what the ``pca`` method's frames are of."""
        core_pc = _with_normals(_cloud(core, voxel_mm=self.params.voxel_mm), self.params)
        self.core_mm = np.asarray(core_pc.points)
        """The core cloud, downsampled."""
        self.core_found_mm = self.core_mm[
            _flat_enough(np.abs(np.asarray(core_pc.normals)[:, 2]), self.params)
        ]
        """Its faces no steeper than ``max_incidence_deg``: what ``matched_reference_fraction``
        counts. A steep wall, seen at grazing incidence, returns on one scan and not on the
        next: a standing core tilted 15° at its reference showed its wall (65-75° from the
        beam) on none of an unchanged put-back's scans, so 22 % of its core read "not found
        again" and the verdict said it changed (issue 24)."""

    @property
    def n_points(self) -> int:
        return len(self.points_mm)

    def start_residual_mm(self, points_mm: FloatArray, *, cap_mm: float = 0.2) -> float:
        """Median point-to-plane distance of current points (moved by a candidate start) to
        the downsampled reference, each at most ``cap_mm`` (as is one with no match within
        it): how far off a start is, across the surface, for one KD-tree query."""
        index = self.coarse_index
        d, j = index.query(points_mm, k=1, distance_upper_bound=cap_mm)
        ok = np.isfinite(d)
        r = np.full(len(points_mm), cap_mm)
        X, idx = points_mm[ok], j[ok]
        r[ok] = np.abs(np.einsum("ij,ij->i", X - index.data[idx], self._coarse_normals[idx]))
        return float(np.median(r)) if len(r) else cap_mm

    def distances_mm(self, points_mm: npt.ArrayLike) -> FloatArray:
        """Distance of each point to the nearest point of the downsampled reference."""
        d, _ = self.kdtree.query(np.asarray(points_mm, dtype=np.float64), k=1)
        return np.asarray(d, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class SourceClouds:
    """The current cloud prepared for ICP."""

    coarse: o3d.geometry.PointCloud
    """Downsampled, all of it: the coarse scales need every constraint to stay stable."""
    fine: o3d.geometry.PointCloud
    """Full density (up to ``max_fine_points``), steep faces left out: for accuracy. Without
    normals where they came from the grid (``IcpParams.source_normals``)."""

    @staticmethod
    def of(points_mm: npt.ArrayLike, params: IcpParams) -> SourceClouds:
        P = np.asarray(points_mm, dtype=np.float64)
        fine = (
            P
            if len(P) <= params.max_fine_points
            else P[:: math.ceil(len(P) / params.max_fine_points)]
        )
        cos_z = None
        if params.source_normals == "grid":  # a subsample (every k-th) is on the grid too
            cos_z = incidence_cos(fine, radius_mm=params.normal_radius_mm, max_nn=NORMAL_MAX_NN)
        if cos_z is None:
            fine_pc = _not_steep(_with_normals(_cloud(fine, voxel_mm=0.0), params), params)
        else:
            fine_pc = _cloud(fine[_flat_enough(cos_z, params)], voxel_mm=0.0)
        return SourceClouds(coarse=_cloud(P, voxel_mm=params.voxel_mm), fine=fine_pc)


def register(
    reference: ReferenceModel,
    source: SourceClouds | npt.ArrayLike,
    *,
    T_init: npt.ArrayLike,
    init: str = "given",
    scales: Literal["all", "coarse", "fine"] = "all",
) -> IcpResult:
    """Multi-scale point-to-plane ICP (Tukey kernel) of the current cloud (points, or
    ``SourceClouds``) onto the reference, from ``T_init`` (current → reference). The
    coarse scales use the downsampled current cloud, the finest the full-density one."""
    p = reference.params
    src = source if isinstance(source, SourceClouds) else SourceClouds.of(source, p)
    stages = list(zip(p.max_correspondence_mm, p.max_iterations, strict=True))
    T = np.asarray(T_init, dtype=np.float64).copy()
    fitness = rmse = 0.0
    if scales != "fine" and len(stages) > 1:
        if p.fast:
            T, fitness, rmse = icp_stepped(
                reference.cloud_coarse, src.coarse, T, stages[:-1], p,
                step_deg=p.coarse_step_deg, step_mm=p.coarse_step_mm,
            )  # fmt: skip
        else:
            T, fitness, rmse = icp_scales(reference.cloud_coarse, src.coarse, T, stages[:-1], p)
    if scales != "coarse":
        T, fitness, rmse = icp_scales(reference.fine_target, src.fine, T, stages[-1:], p)
    return IcpResult(T_ref_cur=T, fitness=fitness, inlier_rmse_mm=rmse, init=init)
