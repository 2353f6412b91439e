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
scale stops once periodic (``_periodic``, ``IcpParams.cycle_chunk``) and runs as a numba
kernel onto the reference indexed by its A-scan grid (``icp_fine``: Open3D's algorithm
without its KD-tree rebuilt per call and its radius search per point; Open3D stays the full
path's and a reference off a grid's).

The pose from the candidates, the global start and the scale fit: ``icp_pose``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial import cKDTree

from server.geometry.pca import pca_frame
from server.geometry.transforms import FloatArray, apply_T
from server.servo import icp_fine, icp_normals, icp_scale_fast, nearest
from server.servo.icp_fine import LatticeTarget
from server.servo.icp_normals import incidence_cos
from server.servo.icp_scale import ScaleFitParams
from server.servo.icp_tukey import Tukey, sigma_k, tukey_rule
from server.servo.nearest import CellIndex

_reg = o3d.pipelines.registration
_NORMAL_MAX_NN = 30
"""Neighbours of a normal at most (within ``IcpParams.normal_radius_mm``)."""


@dataclasses.dataclass(frozen=True)
class IcpParams:
    """Parameters of the multi-scale ICP."""

    voxel_mm: float = 0.05
    """Voxel size of the downsampled clouds (the reference; the current at coarse scales)."""
    fine_target_voxel_mm: float = 0.0
    """Voxel size of the reference cloud the finest scale registers onto; 0: all of it. The
    A-scan grid already samples it regularly; averaged into voxels that do not fit the grid
    (50 µm on a 40 µm grid), the target's points sit off its surface by a pattern of their
    own, and a scan registered onto its own reference came out 0.04° off (the ant, ``rig``
    realism, half preset)."""
    normal_radius_mm: float = 0.15
    """Neighbourhood radius of the normals (at most 30 neighbours)."""
    max_correspondence_mm: tuple[float, ...] = (0.5, 0.2, 0.08)
    """Correspondence distance of each scale, coarse to fine; the last one is "fine"."""
    max_iterations: tuple[int, ...] = (30, 30, 50)
    """Iterations per scale."""
    tukey_fraction: float = 0.5
    """Tukey's k at each coarse scale = this x the scale's correspondence distance."""
    fine_tukey_mm: float = 0.01
    """Tukey's k at the finest scale, at least; ``fine_tukey_sigmas`` robust sigmas of its
    residuals where that is more (at most the coarse scales' rule). Where a scan samples the
    surface between the reference's A-scans, a match on a crease (where the ant's segments
    meet), an edge or a speckle outlier is off by 2-30 µm at the true pose, always to one
    side; with k at 40 µm (half the distance, as the coarse scales) those pulled the pose
    along its weakest direction, the ant's roll: 0.19° rms off over 12 placements within
    20 µm and 0.3° of its reference (full preset, ``rig``; 0.13° on ideal data); at 10 µm
    0.057° (0.058° ideal). 5 µm gave 0.10°, 20 µm 0.08°."""
    fine_tukey_sigmas: float = 4.685
    """Tukey's k at the finest scale in robust sigmas (1.4826 x the median |residual| of its
    matches where it starts; 4.685: Tukey's constant, 95 % efficiency under Gaussian noise),
    where that exceeds ``fine_tukey_mm``: a deformed sample's residuals spread over ±10-20 µm
    by its deformation, and a 10 µm k fitted the part that moved least (the deformed branch
    0.84° from the rigid motion of its material, where 40 µm gave 0.2°). An unchanged
    sample's sigma is ~1 µm at ``rig``: the floor holds. 0: the floor alone."""
    max_incidence_deg: float = 45.0
    """Points whose normal leaves the scanner's axis by more are left out (steep faces, rim)
    unless that would leave fewer than ``min_kept_fraction`` of them."""
    min_kept_fraction: float = 0.3
    """Share of the points the steepness filter keeps at least (the flattest ones)."""
    source_normals: Literal["grid", "open3d"] = "grid"
    """How the current cloud's normals (the steepness filter's only use of them: point-to-plane
    ICP uses the reference's) are found: "grid", Open3D's neighbourhood (``normal_radius_mm``,
    30 nearest) walked on the A-scan grid the cloud comes off (``icp_normals``, ~3x faster;
    the same kept points on the rig's scans), or Open3D's own ``estimate_normals``, the oracle
    and the fallback for a cloud off a grid."""
    max_fine_points: int = 20000
    """The finest scale's current cloud is subsampled (every k-th point) beyond this."""
    max_init_disagreement_deg: float = 30.0
    """A PCA initialisation whose rotation leaves the previous estimate's by more is rejected:
    a flipped or swapped PCA frame is off by 90-180°, while the loop's own steps (it passes
    the previous estimate as it was, before its last move) reach ~20° early in a trial. No
    translation test: a flip never moves the centroid, the robot's steps do."""
    flip_candidates: bool = True
    """Without a previous estimate, also try the PCA frame's sign flips (180° about each axis)."""
    min_init_fitness: float = 0.8
    """Without a previous estimate, a fine fit below this fitness also tries a global
    registration (``global_init``): a sample that lost a part moves its PCA frame beyond what
    the coarse scales correct (the fly cut at its abdomen's end: its PCA frame came out 162°
    and 0.6 mm off, no sign flip fitted better than 0.58; the global start fits 0.999)."""
    fpfh_radius_mm: float = 0.4
    """Neighbourhood radius of the FPFH features the global registration matches."""
    scale_fit: bool = True
    """After the rigid scales, a trimmed similarity fit (``icp_scale``): the pose from its
    rigid part about the matched material, the size change reported, not slid into the pose.
    Off by default for now (issue 9): it is measured with the adaptive threshold, and both
    wait for that threshold to hold still within a run."""
    scale: ScaleFitParams = dataclasses.field(default_factory=ScaleFitParams)
    fast: bool = True
    """The fast path (issue 11). The same pose as the full path: identical on the clouds of
    tests/test_icp_speed.py; on the rig's scans of the fly (full preset, 64 estimates held
    and stepped) within 0.06 µm and 0.004° (a coarse scan's: 0.2 µm, 0.014°), under their
    scan-to-scan noise (0.007°; 0.03°): the finest scale started elsewhere can stop at a
    neighbouring minimum. In the steady state, the finest scale straight from the warm
    start (``fine_first_*``); else a coarse scale stops once its iterations stop moving the
    pose (``coarse_step_*``), and a candidate that starts within ``same_basin_*`` of an
    earlier one's coarse result is not run. False: the full path (every scale to its
    iteration count or Open3D's 1e-9 criteria, every candidate): the oracle."""
    cycle_chunk: int = 6
    """The fast path's scales run by ``_icp`` (the finest) stop once they are periodic with a
    period dividing this (``_periodic``): on the rig's scans the finest scale reaches a fixed
    point or a cycle of 2 or 3 iterations (a point flickering in and out of its match) by its
    7th-12th iteration, which Open3D's criteria stop only for a fixed point, so half the
    estimates ran all 50. 0: one Open3D call per scale."""
    cycle_min_first: int = 12
    """The first call's iterations at least (all fixed points and cycles above began by it)."""
    step_chunk: int = 3
    """Iterations before the first step check, doubled after each (every Open3D call
    rebuilds the target's KD-tree)."""
    coarse_step_deg: float = 0.02
    """A coarse scale stops once a chunk moves the pose by less than this and
    ``coarse_step_mm``: there they end in a limit cycle of ~0.006° and ~0.7 µm a step (a
    point flickering in and out of a match), 1e-9 criteria never stop them, and the finest
    scale converges from a few µm off to the same minimum."""
    coarse_step_mm: float = 0.002
    same_basin_deg: float = 2.0
    """A candidate that starts this close (and ``same_basin_mm``) to where an earlier one's
    coarse scales ended lands there too: on the simulated rig's scans (the fly, held and
    stepped, full and coarse patterns) all 186 pairs of warm-start candidates up to 6° and
    1 mm apart ended within 0.06° and 7 µm of each other, which the finest scale takes to
    the same minimum (flipped PCA frames are 90-180° off)."""
    same_basin_mm: float = 0.25
    fine_first_deg: float = 0.5
    """With a previous estimate (the steady state: the sample held, or moved as commanded),
    the finest scale runs straight from the first candidate, without the coarse scales, and
    is kept if it moves the pose by at most this and ``fine_first_mm`` and no other
    candidate leads elsewhere (``_fine_first``): the coarse scales' voxel averaging and steep
    faces put their result a few µm and ~0.03° off the finest scale's minimum, which the
    finest scale then walks back over as many iterations."""
    fine_first_mm: float = 0.05
    fine_first_max_residual_mm: float = 0.004
    """The shortcut is not tried where the first candidate's ``start_residual_mm`` is above
    this (a saving only: it would move beyond ``fine_first_*``): on the rig's scans 1-2.5 µm
    where it held, 6-16 µm where it did not (a coarse scan's tracked PCA frame, 1-3° off)."""
    same_end_deg: float = 0.2
    """Another candidate whose coarse scales end this close (and ``same_end_mm``) to the
    shortcut's result found the same minimum (their limit cycles and the coarse scales' bias
    are ~0.06° and ~7 µm)."""
    same_end_mm: float = 0.02

    def __post_init__(self) -> None:
        if len(self.max_correspondence_mm) != len(self.max_iterations) or not self.max_iterations:
            raise ValueError("one iteration count per correspondence distance, at least one")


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
    surface_offset_um: float | None = None
    """How far the current surface lies beneath the reference's along its normals, µm (> 0: a
    surface layer lost); None where the view cannot tell it (``ScaleFitParams.fit_offset``)."""
    T_fit_ref_cur: FloatArray | None = None
    """4x4 the final fit itself (the similarity ``[[s R, t], [0, 1]]``, current → reference),
    which lays the current cloud on the reference for its change map."""
    overlap_fraction: float | None = None
    """Share of the current (flat-faced) points kept by the scale fit's trimming."""
    matched_reference_fraction: float | None = None
    """Share of the reference surface with a fitted current point within the match distance
    (a cut part, a lost leg leave theirs unmatched; so does a view still far from the
    reference's: meaningful once the sample is back in place)."""


def _cloud(points_mm: npt.ArrayLike, *, voxel_mm: float) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_mm, np.float64)))
    return pc.voxel_down_sample(voxel_mm) if voxel_mm > 0 else pc


def _with_normals(pc: o3d.geometry.PointCloud, params: IcpParams) -> o3d.geometry.PointCloud:
    pc.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=params.normal_radius_mm, max_nn=_NORMAL_MAX_NN)
    )
    # Towards the scanner (-z): not needed by point-to-plane, but by viewers.
    pc.orient_normals_to_align_with_direction(np.array([0.0, 0.0, -1.0]))
    return pc


def _not_steep(pc: o3d.geometry.PointCloud, params: IcpParams) -> o3d.geometry.PointCloud:
    """The points (with normals) of faces no steeper than ``max_incidence_deg``."""
    return pc.select_by_index(_flat_enough(np.abs(np.asarray(pc.normals)[:, 2]), params))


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
    ) -> None:
        """``points_mm``: the segmented reference cloud (oct frame); ``T_oct_sample``: its
        object frame (the stored reference pose; default: its PCA frame);
        ``core_points_mm``: its part without the thin detail (the opened cloud; default: all
        of it), whose share found again tells a changed sample (legs flicker in and out)."""
        self.params = params or IcpParams()
        if self.params.source_normals == "grid":
            icp_normals.warm_up()  # compiled (or loaded) here, not in the loop's first estimate
        if self.params.fast:
            icp_fine.warm_up()
            nearest.warm_up()
            icp_scale_fast.warm_up()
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
            self.coarse_index = CellIndex(
                self.kdtree.data, 0.7 * self.params.voxel_mm, columns=True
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
        self.core_mm = np.asarray(_cloud(core, voxel_mm=self.params.voxel_mm).points)
        """The core cloud, downsampled: what ``matched_reference_fraction`` counts."""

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
            cos_z = incidence_cos(fine, radius_mm=params.normal_radius_mm, max_nn=_NORMAL_MAX_NN)
        if cos_z is None:
            fine_pc = _not_steep(_with_normals(_cloud(fine, voxel_mm=0.0), params), params)
        else:
            fine_pc = _cloud(fine[_flat_enough(cos_z, params)], voxel_mm=0.0)
        return SourceClouds(coarse=_cloud(P, voxel_mm=params.voxel_mm), fine=fine_pc)


def disagreement(T_a: npt.ArrayLike, T_b: npt.ArrayLike) -> tuple[float, float]:
    """(rotation angle in degrees, translation distance in mm) between two poses."""
    A = np.asarray(T_a, dtype=np.float64)
    B = np.asarray(T_b, dtype=np.float64)
    # |θu| of A^T B in closed form: its skew part is 2 sin θ u, its trace 1 + 2 cos θ (exact
    # at small angles, unlike an arccos; scipy's Rotation was ~0.2 ms a call, ~10 a pose).
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (A[:3, :3].T @ B[:3, :3]).tolist()
    s = math.sqrt((r21 - r12) ** 2 + (r02 - r20) ** 2 + (r10 - r01) ** 2)
    angle = math.degrees(math.atan2(s, r00 + r11 + r22 - 1.0))
    return angle, float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


Target = o3d.geometry.PointCloud | LatticeTarget
"""An ICP target: an Open3D cloud with normals, or the grid-indexed reference (``icp_fine``)."""


def _icp(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    stages: list[tuple[float, int]],
    params: IcpParams,
) -> tuple[FloatArray, float, float]:
    fitness = rmse = 0.0
    for dist, iters in stages:
        rule = tukey_rule(len(source.points), dist, params)
        if params.fast and params.cycle_chunk > 0:
            T_new, fitness, rmse = _periodic(target, source, T, dist, iters, rule, params)
        else:
            T_new, fitness, rmse, _ = _run(target, source, T, dist, iters, rule, params)
        if fitness <= 0.0:  # no match left: it diverged; keep the last sane transform
            break
        T = T_new
    return T, fitness, rmse


def _run(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    dist: float,
    iters: int,
    tukey: Tukey,
    params: IcpParams,
) -> tuple[FloatArray, float, float, float]:
    """One Open3D call (or its kernel onto a ``LatticeTarget``) with Tukey's k by ``tukey``:
    ``iters`` iterations at most, or until the fitness and the residual stop changing (by
    1e-9); also the k it took."""
    P = np.asarray(source.points)
    if isinstance(target, LatticeTarget):
        return target.register(
            P,
            T,
            dist_mm=dist,
            iterations=iters,
            tukey_k=tukey.k,
            k_sigmas=tukey.sigmas,
            k_floor=tukey.floor,
            k_stride=tukey.stride,
        )
    k = tukey.k if tukey.sigmas <= 0.0 else sigma_k(target, apply_T(T, P), tukey, dist)
    estimation = _reg.TransformationEstimationPointToPlane(_reg.TukeyLoss(k=k))
    criteria = _reg.ICPConvergenceCriteria(
        relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=iters
    )
    res = _reg.registration_icp(source, target, dist, T, estimation, criteria)
    T_new = np.asarray(res.transformation, dtype=np.float64).copy()
    return T_new, float(res.fitness), float(res.inlier_rmse), k


def _periodic(
    target: Target,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    dist: float,
    iters: int,
    tukey: Tukey,
    params: IcpParams,
) -> tuple[FloatArray, float, float]:
    """``_run``'s result in fewer iterations where the scale ends periodic (``cycle_chunk``):
    ICP's state is its transform alone, so once ``cycle_chunk`` more iterations bring it
    back to where it was (and its fitness and residual), it cycles with a period dividing
    that, and the transform after ``iters`` is the one it has at any iteration a multiple
    of that chunk before: the first call's length is such that one is. A scale that
    converges stops in the first call, as ``_run``, and the second ends where it began."""
    chunk = params.cycle_chunk
    if iters < params.cycle_min_first + chunk:
        return _run(target, source, T, dist, iters, tukey, params)[:3]
    first = iters - chunk * ((iters - params.cycle_min_first) // chunk)
    T_a, fitness, rmse, k = _run(target, source, T, dist, first, tukey, params)
    fixed = Tukey(k)  # the chunks after the first go on with its k
    done = first
    while done < iters and fitness > 0.0:
        T_b, fit_b, rmse_b, _ = _run(target, source, T_a, dist, chunk, fixed, params)
        angle_deg, moved_mm = disagreement(T_a, T_b)
        # Back within 1e-5° and 10 nm: a cycle's return (to rounding), or a fixed point's
        # creep (Open3D's criteria stop on the fitness and the residual, while another call
        # from there still moves the transform by ~1e-6°, decaying).
        back = angle_deg < 1e-5 and moved_mm < 1e-5
        if back and abs(fit_b - fitness) < 1e-9 and abs(rmse_b - rmse) < 1e-9:
            break  # periodic: T_a is the transform after ``iters``
        T_a, fitness, rmse, done = T_b, fit_b, rmse_b, done + chunk
    return T_a, fitness, rmse


def _icp_stepped(
    target: o3d.geometry.PointCloud,
    source: o3d.geometry.PointCloud,
    T: FloatArray,
    stages: list[tuple[float, int]],
    params: IcpParams,
    *,
    step_deg: float,
    step_mm: float,
) -> tuple[FloatArray, float, float]:
    """``_icp``, each scale stopped once a chunk of iterations moves the pose by less than
    the step tolerance: at 1e-9 Open3D's criteria rarely stop a coarse scale, where one
    point flickering in and out of the match distance changes the fitness every iteration
    while the pose has long stopped moving."""
    fitness = rmse = 0.0
    for dist, iters in stages:
        estimation = _reg.TransformationEstimationPointToPlane(
            _reg.TukeyLoss(k=params.tukey_fraction * dist)
        )
        done, chunk = 0, params.step_chunk
        while done < iters:
            n = min(chunk, iters - done)
            chunk *= 2  # few calls where it does not settle (a flipped candidate wanders)
            criteria = _reg.ICPConvergenceCriteria(
                relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=n
            )
            res = _reg.registration_icp(source, target, dist, T, estimation, criteria)
            fitness, rmse = float(res.fitness), float(res.inlier_rmse)
            if fitness <= 0.0:  # diverged: keep the last sane transform (as ``_icp``)
                return T, fitness, rmse
            T_new = np.asarray(res.transformation, dtype=np.float64).copy()
            angle_deg, moved_mm = disagreement(T, T_new)
            T, done = T_new, done + n
            if angle_deg < step_deg and moved_mm < step_mm:
                break
    return T, fitness, rmse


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
            T, fitness, rmse = _icp_stepped(
                reference.cloud_coarse, src.coarse, T, stages[:-1], p,
                step_deg=p.coarse_step_deg, step_mm=p.coarse_step_mm,
            )  # fmt: skip
        else:
            T, fitness, rmse = _icp(reference.cloud_coarse, src.coarse, T, stages[:-1], p)
    if scales != "coarse":
        T, fitness, rmse = _icp(reference.fine_target, src.fine, T, stages[-1:], p)
    return IcpResult(T_ref_cur=T, fitness=fitness, inlier_rmse_mm=rmse, init=init)
