"""Pose of the sample from one C-scan: surface → segmentation → PCA (→ ICP), timed per stage
(SPEC §2; paper, section II-B).

``method="pca"`` is the paper's: ``T_oct_sample`` is the PCA frame of the segmented cloud
(eqs. 1-8) with the deterministic axis order and signs of ``pca_frame``; where a sign is
ill-conditioned, the one closest to the previous estimate (else the reference) wins.
``method="pca+icp"`` (ours, SPEC §2.5) refines it by ICP of the current cloud onto the
reference cloud: ``T_oct_sample = inv(T_icp) · T_oct_sample_ref``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Literal, Required, TypedDict

import numpy as np
import numpy.typing as npt

from server.devices.interfaces import Volume
from server.estimation.artefacts import ArtefactReport, ScanMotion
from server.estimation.estimate_quality import no_pose, pose_quality
from server.estimation.extent import beyond_extent
from server.estimation.free_reading import FreeReading, read_free
from server.estimation.heap import keep_freed_memory
from server.estimation.hypotheses import HypothesisChoice, choose_pca, closest, first_pose
from server.estimation.icp import IcpResult, ReferenceModel
from server.estimation.icp_pose import refine_pose
from server.estimation.motion_fit import corrected, repeated, reported
from server.estimation.observability import Observability, observability
from server.estimation.pca_support import SharedSupport
from server.estimation.pipeline import PlaneHint, segment_volume
from server.estimation.platform_shift import platform_shift_um
from server.estimation.quality import (
    CHANGED_MAX_OFFSET_UM,
    CHANGED_MAX_SCALE_PCT,
    CHANGED_MIN_MATCHED,
    PoseQuality,
    change_words,
)
from server.estimation.reference import make_reference
from server.estimation.segmentation import (
    SegmentationParams,
)
from server.estimation.site import SiteParams, SiteRegion, refine_at_site, site_tre_at
from server.estimation.unseen_layer import SeenGlass, glass_layer_um, seen_glass, without_layer
from server.estimation.verify import MatchFigures, VerifyParams, match_quality
from server.geometry.pca import DEFAULT_MIN_EIGEN_RATIO, PcaFrame, pca_frame
from server.geometry.transforms import FloatArray, invert_T

__all__ = [  # the quality's names are this module's interface too
    "CHANGED_MAX_OFFSET_UM",
    "CHANGED_MAX_SCALE_PCT",
    "CHANGED_MIN_MATCHED",
    "EstimatorOptions",
    "Method",
    "PlaneHint",
    "PoseEstimate",
    "PoseEstimator",
    "PoseQuality",
    "change_words",
    "make_reference",
]

Method = Literal["pca", "pca+icp"]


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """The sample's pose in one C-scan."""

    T_oct_sample: FloatArray
    """4x4 (mm). All NaN when the cloud has fewer than 4 points: check ``quality.n_points``."""
    quality: PoseQuality
    points_mm: FloatArray
    """The segmented cloud (n, 3), oct frame."""
    method: str
    timings_s: dict[str, float]
    """Seconds per stage: "surface", "segment", "pca", "icp", "verify", "total"."""
    T_oct_pca: FloatArray | None = None
    """The PCA frame of this cloud (equal to ``T_oct_sample`` for ``method="pca"``)."""
    icp_init: str | None = None
    """Which ICP initialisation won ("pca", "previous", "pca-tracked", "pca-flip-x", …)."""
    T_fit_ref_cur: FloatArray | None = None
    """4x4 the final registration (a similarity: current → reference) that lays
    ``points_mm`` on the reference cloud: the change map's (``api.comparison.change_map``)."""
    artefacts: ArtefactReport | None = None
    """What the C-scan showed besides the sample and what was done about it (``defences``;
    None: an estimate of points, or the defences off)."""
    free: FreeReading | None = None
    """The DoF the reference's shape leaves undetermined, as this estimate read them (the
    pose is held along them: ``free_reading.read_free``); None where there are none."""
    hypotheses: HypothesisChoice | None = None
    """A run's first estimate (no previous one, with a reference): which PCA frame hypothesis
    was kept and how clearly (``hypotheses``); None otherwise."""


class EstimatorOptions(TypedDict, total=False):
    """``PoseEstimator``'s keyword arguments, for a subclass that passes them on
    (``servo.session.ObservedEstimator``)."""

    method: Method
    params: Required[SegmentationParams]
    reference: ReferenceModel | None
    min_eigen_ratio: float
    verify: VerifyParams
    site: SiteRegion | None
    site_params: SiteParams


class PoseEstimator:
    """Volume → ``PoseEstimate``. One per reference (it holds the reference model)."""

    def __init__(
        self,
        *,
        method: Method = "pca+icp",
        params: SegmentationParams,
        reference: ReferenceModel | None = None,
        min_eigen_ratio: float = DEFAULT_MIN_EIGEN_RATIO,
        verify: VerifyParams = VerifyParams(),
        site: SiteRegion | None = None,
        site_params: SiteParams = SiteParams(),
    ) -> None:
        """``verify``: the match check's distances and its floor (``matched``); ``site``: a
        marked site of the reference, whose estimated TRE each ``pca+icp`` estimate reports
        and, where ``site.weighted``, to which its registration is weighted (``site``)."""
        if method not in ("pca", "pca+icp"):
            raise ValueError(f"unknown method {method!r}; choose 'pca' or 'pca+icp'")
        if method == "pca+icp" and reference is None:
            raise ValueError("method 'pca+icp' needs a reference model (make_reference)")
        keep_freed_memory()  # a temporary's pages reused, not faulted in again (``heap``)
        self.method: Method = method
        self.params = params
        self.reference = reference
        self.min_eigen_ratio = min_eigen_ratio
        self.verify = verify
        self.site = site
        self.site_params = site_params
        # The last estimate this estimator returned: when the caller passes it back as the
        # previous one, its PCA-to-object offset carries the new PCA frame into the
        # reference's convention, following the motion since (see icp_pose.initialisations).
        self._last: PoseEstimate | None = None
        # The lateral pitch of the grid the last estimate's cloud came off, and this one's:
        # the PCA-to-object offset holds only between clouds of one grid (the ant's PCA frame
        # on a 4x coarser grid turned ~1° from the full one's, and carried over, that start
        # led ICP to a minimum 1.27° off on the first full scan).
        self._last_grid: tuple[float, float] | None = None
        self._grid: tuple[float, float] | None = None
        # The surface threshold of the last volume: kept while the noise floor stays put.
        self._threshold: int | None = None
        self._observability: Observability | None = None
        self._first_free: FreeReading | None = None
        # The last scan's motion (and its offsets) where it asked for a rescan (``_knocked``).
        self._knock: tuple[ScanMotion, FloatArray | None] | None = None
        self._support = SharedSupport()  # ``pca``'s: the reference's half kept
        self._glass: SeenGlass | None = None  # the last coverslip seen (``unseen_layer``)

    def observability(self) -> Observability | None:
        """Which DoF the reference's shape leaves undetermined (None without a reference)."""
        if self._observability is None and self.reference is not None:
            self._observability = observability(self.reference)
            if any(dof.rotation for dof in self._observability.free):
                self.reference.size_per_axis = False  # a strain across it reads the roll
        return self._observability

    def estimate(
        self,
        volume: Volume,
        *,
        platform_plane_hint: PlaneHint | None = None,
        previous_T_oct_sample: npt.ArrayLike | None = None,
        predicted_T_oct_sample: npt.ArrayLike | None = None,
    ) -> PoseEstimate:
        """The sample's pose in ``volume``. ``platform_plane_hint``: (point, unit normal) of
        the platform's top in the oct frame, from the hand-eye estimate and the robot's
        pose; ``previous_T_oct_sample``: the last good estimate, which a disagreeing PCA
        initialisation cannot override; ``predicted_T_oct_sample``: it moved by the step
        the robot was commanded since (ICP's first start, ``icp_pose.initialisations``)."""
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        self._grid = (volume.voxel_size_um[0], volume.voxel_size_um[1])
        seg, self._threshold, report, offset = segment_volume(
            volume, self.params, platform_plane_hint, timings, self._threshold
        )
        out = self.estimate_points(
            seg.points_mm,
            icp_points_mm=seg.detail_points_mm,
            touches_fov_border=seg.touches_fov_border,
            previous_T_oct_sample=previous_T_oct_sample,
            predicted_T_oct_sample=predicted_T_oct_sample,
            timings=timings,
            t_start=t0,
            artefacts=report,
        )
        # The platform against the robot's prediction, and against the reference's: an
        # optical layer that no face shows (``platform_shift``).
        ref = None if self.reference is None else self.reference.platform_offset_um
        shift = platform_shift_um(offset, ref)
        quality = dataclasses.replace(
            out.quality, platform_offset_um=offset, platform_shift_um=shift
        )
        out = dataclasses.replace(out, quality=quality)
        # A coverslip seen is remembered; unseen, its delay is taken off where the platform
        # tells it (``unseen_layer``).
        self._glass = seen_glass(report, out.T_oct_sample) or self._glass
        layer = glass_layer_um(report, shift, self._glass, out.T_oct_sample)
        return out if layer is None else dataclasses.replace(out, **without_layer(out, layer))

    def estimate_points(
        self,
        points_mm: npt.ArrayLike,
        *,
        icp_points_mm: npt.ArrayLike | None = None,
        touches_fov_border: bool = False,
        previous_T_oct_sample: npt.ArrayLike | None = None,
        predicted_T_oct_sample: npt.ArrayLike | None = None,
        timings: dict[str, float] | None = None,
        t_start: float | None = None,
        artefacts: ArtefactReport | None = None,
    ) -> PoseEstimate:
        """The pose of an already segmented (n, 3) cloud (the PCA and ICP stages);
        ``icp_points_mm``: the cloud with its detail for ICP (default: the same);
        ``artefacts``: the volume's defences' report (its motion read again here against
        the reference, and taken off, for ``pca+icp``)."""
        t0 = time.perf_counter() if t_start is None else t_start
        timings = {} if timings is None else timings
        t1 = time.perf_counter()
        P = np.asarray(points_mm, dtype=np.float64)
        # The cloud kept (stored with a biopsy, registered by ICP): with its detail if given.
        cloud = P if icp_points_mm is None else np.asarray(icp_points_mm, dtype=np.float64)
        prev = None if previous_T_oct_sample is None else np.asarray(previous_T_oct_sample, float)
        ahead = (
            None if predicted_T_oct_sample is None else np.asarray(predicted_T_oct_sample, float)
        )
        if len(P) < 4:
            T_none, quality = no_pose(P, touches_fov_border=touches_fov_border)
            timings.update(pca=0.0, total=time.perf_counter() - t0)
            return PoseEstimate(T_none, quality, P, self.method, timings, artefacts=artefacts)

        frame = self._pca(P, prev)
        t2 = time.perf_counter()
        timings["pca"] = t2 - t1
        T, res, choice = self._register(frame, cloud, prev, ahead)
        if self.method == "pca" and self.reference is not None and self._grid is not None:
            T = self._support.pose(  # the frames of the material both clouds hold
                self.reference.core_points_mm,
                self.reference.T_oct_sample,
                P,
                T,
                pitch_mm=max(self._grid) / 1000.0,
            )
            timings["pca"] = time.perf_counter() - t1  # the frames of the shared part too
        if res is not None and artefacts is not None and self._grid is not None:
            assert self.reference is not None
            fix = corrected(
                self.reference, cloud, T_oct_sample=T, res=res, dy_mm=self._grid[1] / 1000.0
            )
            cloud, T, res = fix.points_mm, fix.T_oct_sample, fix.res
            artefacts = self._knocked(reported(artefacts, fix.motion), fix.offsets_um)
        T, res, fitted = self._in_extent(cloud, T, res, prev)
        T, site_tre_um = self._at_site(fitted, T, res)
        t3 = time.perf_counter()
        if self.method == "pca+icp":  # pca alone has no ICP stage, not one of a few µs
            timings["icp"] = t3 - t2
        match = self._match(fitted, T, None if res is None else res.fitness)
        free = None
        if match is not None and not match.matched:
            T = np.full((4, 4), np.nan)  # no pose: never the start an ICP that matched nothing kept
        elif self._free():
            assert self.reference is not None and self._observability is not None
            first = None if prev is None else self._first_free
            T, free = read_free(
                self.reference, self._observability, fitted, T_oct_sample=T, first=first
            )
            if prev is None:  # a run's first estimate: how far its shape tells its free DoF
                self._first_free = free
        t4 = time.perf_counter()
        if match is not None:
            timings["verify"] = t4 - t3
        timings["total"] = t4 - t0
        quality = pose_quality(
            frame,
            degenerate=frame.degenerate(self.min_eigen_ratio),
            touches_fov_border=touches_fov_border,
            res=res,
            match=match,
            table_um=None if artefacts is None else artefacts.table_um,
        )
        out = PoseEstimate(
            T_oct_sample=T,
            quality=dataclasses.replace(quality, site_tre_estimate_um=site_tre_um),
            points_mm=cloud,
            method=self.method,
            timings_s=timings,
            T_oct_pca=frame.T_oct_sample,
            icp_init=None if res is None else res.init,
            T_fit_ref_cur=None if res is None else res.T_fit_ref_cur,
            hypotheses=choice,
            free=free,
            artefacts=artefacts,
        )
        if out.quality.matched:  # an unmatched one carries nothing over to the next
            self._last, self._last_grid = out, self._grid
        return out

    def _register(
        self,
        frame: PcaFrame,
        cloud: FloatArray,
        prev: FloatArray | None,
        ahead: FloatArray | None = None,
    ) -> tuple[FloatArray, IcpResult | None, HypothesisChoice | None]:
        """The pose from the PCA frame: ICP onto the reference (``pca+icp``; a run's first
        estimate tries every frame hypothesis, issue 24; a later one starts first from
        ``ahead``, the prediction), or the frame itself, signed by the reference's best
        match (first) or the last estimate (``pca``)."""
        T, res, choice = frame.T_oct_sample, None, None
        pitch_mm = 0.0 if self._grid is None else max(self._grid) / 1000.0
        if self.method == "pca+icp":
            assert self.reference is not None  # the constructor's check
            self.observability()  # before any size fit: ``ReferenceModel.size_per_axis``
            if prev is None:  # every frame hypothesis (issue 24)
                return first_pose(
                    self.reference, cloud, frame=frame, pitch_mm=pitch_mm, verify=self.verify
                )
            if self._free():  # from the last estimate alone: PCA frames turn along it
                memory = self._memory(T, prev, across_grids=True)
                memory.pop("T_tracked", None)
                T, res = refine_pose(
                    self.reference, cloud, T_pca=prev, T_previous=prev, T_predicted=ahead, **memory
                )
            else:
                memory = self._memory(T, prev)
                T, res = refine_pose(
                    self.reference, cloud, T_pca=T, T_previous=prev, T_predicted=ahead, **memory
                )
        elif prev is None and self.reference is not None:
            T, choice = choose_pca(
                self.reference, cloud, frame=frame, pitch_mm=pitch_mm, verify=self.verify
            )
        elif prev is not None:
            T = closest(frame, prev)
        return T, res, choice

    def _knocked(
        self, artefacts: ArtefactReport | None, offsets_um: FloatArray | None
    ) -> ArtefactReport | None:
        """``artefacts`` with its rescan taken back where its motion repeats the last scan's
        rescan (``motion_fit.repeated``): the view's own shape, not a knock."""
        if artefacts is None or artefacts.motion is None or not artefacts.rescan:
            self._knock = None
            return artefacts
        last, self._knock = self._knock, (artefacts.motion, offsets_um)
        if last is None or not repeated(artefacts.motion, offsets_um, last):
            return artefacts
        still = dataclasses.replace(artefacts.motion, rescan=False)
        return dataclasses.replace(artefacts, motion=still)

    def _in_extent(
        self, cloud: FloatArray, T: FloatArray, res: IcpResult | None, prev: FloatArray | None
    ) -> tuple[FloatArray, IcpResult | None, FloatArray]:
        """A later estimate registered again without its points beyond the reference's
        extent, where they are a small part (``extent``), and the cloud it was registered
        with (the whole of it otherwise: a run's first estimate, ``pca``)."""
        if res is None or prev is None or self.reference is None:
            return T, res, cloud
        beyond = beyond_extent(self.reference, cloud, T_oct_sample=T)
        if beyond is None:
            return T, res, cloud
        kept = cloud[~beyond]
        T_kept, res_kept = refine_pose(self.reference, kept, T_pca=T, T_previous=T)
        return T_kept, res_kept, kept

    def _at_site(
        self, cloud: FloatArray, T: FloatArray, res: IcpResult | None
    ) -> tuple[FloatArray, float | None]:
        """With a marked site and a registration: the pose weighted to the site (where
        ``site.weighted``) and the site's estimated TRE (µm); else ``T`` and None."""
        site, reference = self.site, self.reference
        if site is None or res is None or reference is None or not np.all(np.isfinite(T)):
            return T, None
        T_ref_cur = reference.T_oct_sample @ invert_T(T)
        pitch_mm = 0.0 if self._grid is None else max(self._grid) / 1000.0
        params = self.site_params
        if not site.weighted:
            return T, site_tre_at(
                reference, cloud, T_ref_cur=T_ref_cur, site=site, params=params, pitch_mm=pitch_mm
            )
        fit = refine_at_site(
            reference, cloud, T_ref_cur=T_ref_cur, site=site, params=params, pitch_mm=pitch_mm
        )
        return invert_T(fit.T_ref_cur) @ reference.T_oct_sample, fit.tre_std_um

    def _pca(self, P: FloatArray, prev: FloatArray | None) -> PcaFrame:
        """The cloud's PCA frame, its signs from the previous estimate where there is one."""
        if prev is not None:
            # Tracking: between two iterations the sample turns by a few degrees at most, so
            # the sign closest to the last estimate is right even where a third moment is
            # strong but changes sign with the view (the ant's does); the loop's jump check
            # catches what is left. The moments sign the first estimate and the reference.
            return pca_frame(P, R_reference=prev[:3, :3], min_skewness=math.inf)
        R_ref = None if self.reference is None else self.reference.T_oct_sample[:3, :3]
        return pca_frame(P, R_reference=R_ref)

    def _free(self) -> bool:
        obs = self.observability()
        return obs is not None and bool(obs.free)

    def _match(
        self, cloud: FloatArray, T: FloatArray, fitness: float | None
    ) -> MatchFigures | None:
        """The match figures of the estimate ``T`` (None without a reference to match)."""
        if self.reference is None:
            return None
        pitch_mm = 0.0 if self._grid is None else max(self._grid) / 1000.0
        return match_quality(
            self.reference,
            cloud,
            T_oct_sample=T,
            pitch_mm=pitch_mm,
            fitness=fitness,
            params=self.verify,
        )

    def _memory(
        self, T_pca: FloatArray, prev: FloatArray | None, *, across_grids: bool = False
    ) -> dict[str, FloatArray]:
        """Initialisations from the last estimate, when ``prev`` is that very estimate: the
        new PCA frame carried into the reference's convention by the last PCA-to-object
        offset ("T_tracked"), and the previous pose moved by the centroid's displacement
        ("T_shifted"). Both follow the motion since, which ``prev`` alone does not; neither
        holds across grids (the PCA frame and centroid of a cloud move with its sampling),
        except the shifted one with ``across_grids``: for a shape with a free DoF, whose
        only other start is ``prev`` from before the step. The first window after a whole
        step from a coarse look began ICP ~0.4 mm off a standing core, which then matched
        nothing (issue 24, the domain run's trial 176); the centroid's sampling bias across
        grids is tens of µm, well inside ICP's reach, and the fit still chooses."""
        last = self._last
        if prev is None or last is None or last.T_oct_pca is None:
            return {}
        same_grid = self._grid == self._last_grid
        if not (same_grid or across_grids):
            return {}
        if not np.allclose(prev, last.T_oct_sample, atol=1e-9):
            return {}
        shifted = prev.copy()
        shifted[:3, 3] += T_pca[:3, 3] - last.T_oct_pca[:3, 3]
        if not same_grid:
            return {"T_shifted": shifted}
        return {
            "T_tracked": T_pca @ (invert_T(last.T_oct_pca) @ last.T_oct_sample),
            "T_shifted": shifted,
        }
