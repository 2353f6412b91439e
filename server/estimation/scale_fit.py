"""The scale fit's parameters and the equations one of its iterations builds (``icp_scale``),
in a module of their own: the plain fit and its numba twin (``fast.icp_scale``) both fill
them in, and neither imports the other's types."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt

from server.geometry.transforms import FloatArray


@dataclasses.dataclass(frozen=True)
class ScaleFitParams:
    """Parameters of the similarity refinement."""

    start_distance_mm: float = 0.2
    """Correspondence distance of the first iteration: wide enough for both ends of a sample
    that shrank by a few % while the rigid fit held one end."""
    final_distance_mm: float = 0.08
    """It shrinks (x0.7 per iteration) to this, the rigid ICP's finest."""
    trim_sigmas: float = 3.0
    """Correspondences beyond this many robust sigmas of the point-to-plane residual go."""
    min_sigma_mm: float = 0.002
    """Floor of that sigma (a noise-free cloud would otherwise trim itself to nothing)."""
    max_iterations: int = 8
    """Gauss-Newton iterations at most. The correspondence distance reaches its final value at
    the fourth; on the rig's scans the trimmed set then flickers and the fit ends in a limit
    cycle (~0.003 % in scale a step) that the step criteria below never stop: 8 instead of
    15 moved the reported scale by at most 0.006 % on the fly's (full preset, held and
    stepped, full and coarse patterns; its scan-to-scan scatter is ~0.03 %), halving the
    fit's time; clean clouds converge in 5-9 (a 5 % shrinkage: within 0.0001 % at 8)."""
    max_points: int = 8000
    """The current cloud is subsampled (every k-th point) beyond this."""
    match_distance_mm: float = 0.1
    """A reference point is matched when a fitted current point lies this close (two
    downsampling voxels: what a voxel grid's resampling leaves between two scans)."""
    max_scale_change: float = 0.2
    """|s - 1| beyond this is not a shrinkage but a failed fit: the rigid result stands."""
    min_scale_sensitivity_mm: float = 0.08
    """The scale is fitted only where it is observable: where a unit scale change, after the
    rigid motion that best compensates it, still moves the points by this much (rms, along
    their normals; 0.1 mm is 1 µm per 1 %), or by ``weak_scale_sensitivity_mm`` where enough
    points carry it (``min_scale_information_mm``). A flat top view whose ends are steep
    cannot tell a size change from a shift: there the fit is rigid and no scale is reported.
    Measured (half / full / quarter preset): the fly 0.14 / 0.16 / 0.085, the ant 0.19 /
    0.23 / 0.13, the branch (a bent cylinder with steep ends) 0.048 / 0.059 / 0.03-0.06."""
    weak_scale_sensitivity_mm: float = 0.04
    """A view that tells the size less well (the branch) has its scale fitted where ...
    Rigidly, the branch shrunk by 3 % ended 0.22° and 20 µm off at ``rig`` realism (its
    robust kernel holds one end); with its scale 0.03-0.09° (half preset) and 0.05-0.06°
    (full), reading -2.1 to -3.1 % (its steep ends carry the size, and another session's
    brightness moves where they are detected); unchanged, it reads within ±0.15 %."""
    min_scale_information_mm: float = 1.1
    """... its sensitivity times the square root of the matched points reaches this (a 1 µm
    residual then leaves the scale a standard error under 0.1 %): the branch at the half
    and full presets (1.3, 1.9), not at the quarter's (at most 1.0, 250 points), where its
    scale scattered by 1 % scan to scan and shook the pose into an oscillation."""
    min_matched_for_scale: float = 0.9
    """A size is measured only on a sample whose reference surface is found again to at least
    this share (``estimator.CHANGED_MIN_MATCHED``): where a part is missing, the trimmed fit
    trades the cut's edge against a scale, and applied scan after scan its scale (and the
    rotation re-fitted through it) scattered by 0.2-0.4° in a servo run (the branch and the
    ant cut by 20 %, ``rig`` realism, half preset), where the rigid fit scattered by < 0.1°.
    There the fit stays rigid and no scale is reported. With ``anisotropic`` (the default)
    the affine fit measures it on a cut sample too (``min_matched_for_cut_scale``): the
    cut branch, fly and ant of ``--trials changed`` converged within 0.02-0.10° with it (half
    preset, ``rig``), the slab cut and shrunk within 5.5 µm / 0.07° (``--trials combined``); a
    whole sample whose view tells no axis on its own keeps this fit."""
    fit_offset: bool = True
    """Fit a uniform offset of the surface along its normals too (an 8th parameter): a
    surface layer lost or gained (erosion, swelling, drying of the surface alone), which a
    rigid or similarity fit takes for a tilt. Measured on the simulator's dense noise-free
    views, the fly eroded by 10 µm: the rigid fit is 0.25° off, the similarity 0.23°, with
    the offset 0.03° (reading 10.0 µm); a fly shrunk by 3 % reads 0.3 µm of offset beside
    its -3.03 %."""
    min_offset_sensitivity: float = 0.04
    """The offset is fitted only beside the scale and where a unit offset, after the rigid
    motion and the scale that best compensate it, still moves the points by this share of
    it (rms). Measured (half / full / quarter preset): the fly 0.053 / 0.10 / 0.041, the ant
    0.083 / 0.14 / 0.084, the branch 0.081 / 0.091 / 0.012."""
    min_scale_beside_offset_mm: float = 0.08
    """... and where the scale is still told from an offset: a unit scale change, after the
    rigid motion and the offset that best compensate it, moves the points by this much (rms;
    the fly 0.12 / 0.15 / 0.078, the ant 0.18 / 0.22 / 0.12, the branch 0.034 / 0.037 /
    0.010). On a cylinder (the branch) an offset is a radial scale: fitted together, the
    branch deformed by 10 µm read +13 % and a 30 µm offset."""
    anisotropic: bool = True
    """Fit the size per axis of the reference's sample frame (``icp_aniso``: a flattening,
    one axis shrinking) where the view tells each, else one isotropic scale (``icp_scale``)."""
    min_axis_sensitivity_mm: float = 0.04
    """An axis's scale is fitted where a unit change of it, after the rigid motion, the
    other axes and the offset took theirs, still moves the points by this much (rms along
    their normals; 0.04 mm is 0.4 µm per 1 %); else it is held (``icp_aniso``). Measured
    at the half preset, ``rig`` (e1, e2, e3): the fly 0.08-0.12, 0.032, 0.065-0.075; the
    ant 0.19, 0.050, 0.060; the slab 0.026, 0.049, 0.010; the branch 0.032-0.035,
    0.038-0.039, 0.025-0.026 (at 0.03 its deformed trial read +7 % and ended 55 µm off)."""
    fit_shear: bool = False
    """Fit the three symmetric shears between told axes too (a strain not aligned with the
    reference's axes). Off: on the fly cut by 20 % and shrunk by 3 % at its reference pose
    (half preset, ``rig``) they traded with the rotation, 0.33-0.40° off against 0.05-0.06°
    without them."""
    max_normal_deg: float = 45.0
    """The anisotropic fit's normal test, where it is given the current points' normals,
    drops a current point whose normal turns more than this from the reference's where it
    lands (a cut face lying where the reference had its top)."""
    min_matched_for_cut_scale: float = 0.6
    """With the anisotropic fit, a size is measured on a cut sample too while at least this
    share of the reference surface is found again (what is left carries it)."""
    min_anisotropy_pct: float = 1.5
    """A whole sample keeps the similarity fit unless its axes' sizes read at least this far
    apart (%): the anisotropic fit on the unchanged ant scattered its roll (0.073° rms over
    placements near its reference on ideal data, 0.090° at ``rig``, against 0.061-0.063° with
    the similarity fit); a flattening of 5 % reads 5.5 % apart, one axis shrunk by 3 % 3.7-4.7."""
    min_points_for_cut_scale: int = 600
    """… and while the current cloud (coarse) has at least this many points: the quarter
    preset's fly (~330) cut by 20 % read +1.4 % and a 10 µm layer where nothing had changed
    in size, and its pose oscillated by ±10 µm (the half preset's ~1050 carry it)."""
    min_applied_offset_mm: float = 0.003
    """A fitted |offset| below this is reported but not applied to the pose (3 µm: an
    unchanged sample reads ±1 µm across sessions at ``rig`` realism, half preset)."""
    min_applied_scale_change: float = 0.005
    """A fitted |s - 1| below this is reported but not applied to the pose: an unchanged
    sample's scale scatters by ~0.1 % scan to scan, and re-fitting the pose through that
    scatter each scan adds rotation noise (0.03° on the fly at the quarter preset) that a
    tight tolerance cannot absorb. Half of ``estimator.CHANGED_MAX_SCALE_PCT``."""


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """What a view can tell besides a rigid motion: the RMS normal displacement that a unit
    change leaves once the best compensating motion has taken what it can (the parameter's
    Schur complement in the unweighted normal equations, per point)."""

    scale_mm: float
    """A unit scale change (1.0: 100 %), against the rigid motion (mm)."""
    scale_beside_offset_mm: float
    """The same against the rigid motion and a normal offset."""
    offset: float
    """A unit normal offset, against the rigid motion and the scale (a share of it)."""
    count: int
    """The matches it was taken over."""

    def scale_observable(self, p: ScaleFitParams) -> bool:
        """The scale can be told (``ScaleFitParams.min_scale_sensitivity_mm`` and after)."""
        if self.scale_mm >= p.min_scale_sensitivity_mm:
            return True
        information_mm = self.scale_mm * math.sqrt(self.count)
        return (
            self.scale_mm >= p.weak_scale_sensitivity_mm
            and information_mm >= p.min_scale_information_mm
        )

    @staticmethod
    def of(A: FloatArray, count: int) -> Sensitivity:
        """From the unweighted normal equations' matrix (8x8, J = [u x n, n, u . n, 1]) of
        ``count`` points."""
        rigid = list(range(6))
        return Sensitivity(
            scale_mm=schur(A, 6, rigid, count),
            scale_beside_offset_mm=schur(A, 6, [*rigid, 7], count),
            offset=schur(A, 7, [*rigid, 6], count),
            count=count,
        )


@dataclasses.dataclass(frozen=True)
class Equations:
    """One Gauss-Newton iteration's trimmed correspondences and normal equations, of all
    eight parameters (rotation, translation, scale, offset: ``fit_similarity`` takes those
    it fits)."""

    kept: npt.NDArray[np.intp]
    """Indices of the source points kept by the trimming."""
    rmse: float
    """RMS point-to-plane residual of those (NaN: none)."""
    A: FloatArray | None
    """(8, 8) the weighted normal equations' matrix; None: fewer than 10 kept."""
    b: FloatArray
    c: FloatArray
    """(3,) the kept points' Tukey-weighted centroid, the rotation's and scale's centre."""
    sensitivity: Sensitivity | None
    """Of the untrimmed matches (first iteration only; else None)."""


def schur(A: FloatArray, k: int, others: list[int], count: int) -> float:
    """RMS displacement per point that a unit change of parameter ``k`` leaves once the
    parameters ``others`` have compensated it (its Schur complement in ``A``)."""
    try:
        B = A[np.ix_(others, others)]
        schur = A[k, k] - A[k, others] @ np.linalg.solve(B, A[others, k])
    except np.linalg.LinAlgError:
        return 0.0
    return math.sqrt(max(float(schur), 0.0) / max(count, 1))
