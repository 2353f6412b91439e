"""ICP's parameters (``icp``), in a module of their own: the Tukey rule (``icp_tukey``) and the
registration both read them, and neither imports the other for them."""

from __future__ import annotations

import dataclasses
from typing import Literal

from server.estimation.scale_fit import ScaleFitParams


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
    min_init_fitness: float = 0.9
    """Without a previous estimate, a fine fit below this fitness also tries a global
    registration (``global_init``): a sample that lost a part moves its PCA frame beyond what
    the coarse scales correct (the fly cut at its abdomen's end: its PCA frame came out 162°
    and 0.6 mm off, no sign flip fitted better than 0.58; the global start fits 0.999). 0.9,
    not 0.8: the branch cut 20 % and shrunk 3 %, put back 15° off, fitted 0.82 at a wrong
    minimum 2.2 mm and 11.8° off, and its next (right) estimate was refused as a jump; the
    global start fits 1.0 there (combined 5, half preset, ``rig``)."""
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
    tests/estimation/test_icp_speed.py; on the rig's scans of the fly (full preset, 64
    estimates held and stepped) within 0.06 µm and 0.004° (a coarse scan's: 0.2 µm, 0.014°),
    under their scan-to-scan noise (0.007°; 0.03°): the finest scale started elsewhere can stop at a
    neighbouring minimum. In the steady state, the finest scale straight from the warm
    start (``fine_first_*``); else a coarse scale stops once its iterations stop moving the
    pose (``coarse_step_*``), and a candidate that starts within ``same_basin_*`` of an
    earlier one's coarse result is not run. False: the full path (every scale to its
    iteration count or Open3D's 1e-9 criteria, every candidate): the oracle."""
    cycle_chunk: int = 6
    """The fast path's scales run by ``icp_run.icp_scales`` (the finest) stop once they are
    periodic with a period dividing this (``icp_run._periodic``): on the rig's scans the
    finest scale reaches a fixed point or a cycle of 2 or 3 iterations (a point flickering in
    and out of its match) by its 7th-12th iteration, which Open3D's criteria stop only for a
    fixed point, so half the estimates ran all 50. 0: one Open3D call per scale."""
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
