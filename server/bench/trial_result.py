"""What one trial of ``octservo demo`` came to (``TrialResult``), and the paper's summary of a
set of them (mean ± std of the per-trial means); their table in TABLE II's form:
``trial_table``."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.bench.rig_breakdown import median_breakdown, stat
from server.devices.sim.realism import Realism
from server.servo.strategy import Strategy

#: A ``converged`` whose true error exceeds this many tolerances counts as a failure.
FALSE_SUCCESS_FACTOR = 3.0
#: A trial with a marked site passes with its TRE there within this of its floor (µm).
SITE_TRE_MARGIN_UM = 5.0


@dataclasses.dataclass(frozen=True)
class TrialResult:
    test: int
    sample: str
    method: str
    converged: bool
    state: str
    reason: str
    iterations: int
    initial_error: list[float]
    """Feature error at the first iteration (paper's sign: reference − current; mm, deg)."""
    final_feature_error: list[float]
    """Last feature error, as the OCT measures it (what the paper reports)."""
    final_true_error: list[float]
    """Ground truth: reference pose − reached pose of the sample's true frame."""
    paper_initial_error: list[float] | None
    wall_s: float
    """Compute wall seconds of the loop (here, rendering the volumes included)."""
    tolerances: tuple[float, float] = (math.nan, math.nan)
    """(tol_t_mm, tol_r_deg) the run was judged with."""
    rig_time_s: float = math.nan
    """Rig seconds of the loop, on the simulated rig's clock: acquisitions, compute, moves
    and settling (the reference scan before it not included)."""
    rig_time_breakdown_s: dict[str, float] | None = None
    """Where ``rig_time_s`` went, each part booked by the device or the loop that spent it
    (``clock.RigTimeCause``): acquisition, move (travel), settle (the wait after each move),
    compute (estimate and control) and idle (an operator's hands); they sum to it."""
    acquisitions: dict[str, dict[str, float]] | None = None
    """Per acquisition pattern kind (full grid, window, coarse): ``count`` and ``seconds``."""
    hand_replacements: int = 0
    """Times the simulated operator put the sample back by hand, following a job's remedy
    (beyond the robot's reach), each 30 s of rig time (``rig_time_s`` counts them)."""
    cover_tilts: list[dict[str, Any]] | None = None
    """Each time the simulated operator tilted the cover, following a job's ``tilt_cover``
    remedy (its reflection blanked the sample), 30 s of rig time each: the cover's kind in
    the simulator and as the scan saw it (``seen``), the tilt asked (deg), its tilt before
    and after (the simulator's ``tilt_deg``: about the platform's y, a liquid's about the
    base's), the seconds and how the run after it ended (``then``). ``artefacts`` stays as
    the trial gave it (None: never tilted)."""
    repositioned_sample: str | None = None
    """The sample put back, when it is not the reference's."""
    change: list[dict[str, Any]] | None = None
    """The trial's change spec, as given."""
    artefacts: dict[str, Any] | None = None
    """The trial's artefacts (of the put-back session), as given."""
    true_scale_change_pct: float | None = None
    """For a change that moved material (shrink, scale, deform): the true size change of the
    material's RMS radius, % (negative: shrunk); per sample axis in the next field."""
    true_scale_change_axes_pct: list[float] | None = None
    visible_fit_error: list[float] | None = None
    """For a changed sample: [µm, deg] between the best rigid fit of the material the OCT
    sees from above and the truth (the fit of all of it): where material moved unevenly (a
    deformation), no estimate from the top view is defined better (``SampleChange``)."""
    estimated_scale_change_pct: float | None = None
    """The last estimate's size change against the reference (``pca+icp``'s scale fit)."""
    estimated_scale_change_axes_pct: list[float] | None = None
    """... per axis of the reference's sample frame (e1, e2, e3), % (the anisotropic fit)."""
    estimated_scale_held: str | None = None
    """Which axes' change the last estimate's view could not tell (held), in words."""
    estimated_surface_offset_um: float | None = None
    """The last estimate's surface offset beneath the reference's, µm (a layer lost)."""
    estimated_deformation_um: float | None = None
    """The last estimate's smooth residual beyond a rigid fit, µm rms (``deformation``)."""
    matched_reference_fraction: float | None = None
    """The last estimate's share of the reference surface matched (``pca+icp``)."""
    flagged_changed: bool | None = None
    """The last estimate flagged the sample as changed (``PoseQuality.changed``)."""
    realism: Realism = "ideal"
    """The simulated scanner's realism level (SPEC §4) the trial ran at."""
    strategy: Strategy = "paper"
    """``paper`` (its law and gains, a full scan every iteration) or ``fast``."""
    patterns: dict[str, int] | None = None
    """Scans per pattern (``fast``: coarse ones while far, the reference's to verify)."""
    true_determined_error: list[float] | None = None
    """Where the reference's shape leaves DoF undetermined (``estimation.observability``):
    the true error without them, which the tolerances judge (None: no such DoF)."""
    undetermined: list[dict[str, Any]] | None = None
    """Per undetermined DoF: its words, the bound the last estimate gave (deg, or mm for a
    slide), the truth's part along it and whether the bound holds."""
    final_estimate_t_um: float | None = None
    """The job's final error estimate from its last scans (``servo.bound``): |t| (µm),"""
    final_estimate_r_deg: float | None = None
    """and the angle (deg); None: too few scans to say."""
    bound95_t_um: float | None = None
    """Its 95 % bound on the true |t| at the end (µm),"""
    bound95_r_deg: float | None = None
    """and on the true angle (deg)."""

    @property
    def bound_holds(self) -> bool | None:
        """Whether the true error (without the undetermined DoF) lay within the reported 95 %
        bound, both parts (None: no bound)."""
        if self.bound95_t_um is None or self.bound95_r_deg is None:
            return None
        e = np.asarray(self._judged_error(), dtype=np.float64)
        if not np.all(np.isfinite(e)):
            return None
        t_um, r_deg = 1000.0 * float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
        return t_um <= self.bound95_t_um and r_deg <= self.bound95_r_deg

    @property
    def rigid_truth(self) -> bool:
        """Whether the sample has one rigid truth to bound: not where its material moved
        (a shrink, a scale, a deformation: issue 23's decision, judged at a site instead);
        a cut or an erosion removes material and leaves the rest rigid."""
        moved = self.visible_fit_error is not None and max(self.visible_fit_error) > 0.0
        scaled = bool(self.true_scale_change_pct)
        return not (moved or scaled)

    def _judged_error(self) -> list[float]:
        """The true error a verdict is judged by: without the undetermined DoF, if any."""
        if self.true_determined_error is not None:
            return self.true_determined_error
        return self.final_true_error

    site_n_points: int | None = None
    """A trial with a marked site (issue 23): the site's material points (its visible
    surface at the reference on a 10 µm grid; those cut away since left out) …"""
    site_tre_rms_um: float | None = None
    """… the true TRE there where the sample ended (rms of each point's position now minus
    at the reference, oct frame, µm) …"""
    site_tre_p95_um: float | None = None
    site_tre_lateral_um: float | None = None
    site_tre_depth_um: float | None = None
    site_tre_floor_um: float | None = None
    """… and what the best rigid motion of the site's own material leaves (µm): the floor
    no rigid estimate can beat (``devices.sim.site_truth``)."""
    site_tre_estimate_um: float | None = None
    """The last estimate's predicted TRE at the site (its pose covariance, µm)."""
    site_weighted: bool | None = None
    """Whether the registration was weighted to the site."""

    @property
    def site_within_floor(self) -> bool:
        """A trial with a marked site: its TRE there within ``SITE_TRE_MARGIN_UM`` of the floor
        of the site's own rigid fit (a deformed sample has no rigid truth worth bounding)."""
        rms, floor = self.site_tre_rms_um, self.site_tre_floor_um
        return rms is not None and floor is not None and rms <= floor + SITE_TRE_MARGIN_UM

    @property
    def false_converged(self) -> bool:
        """``converged`` with a true error norm above 3x a tolerance: a failure in every table
        (the estimate was within tolerance, the sample was not)."""
        if not self.converged:
            return False
        if self.site_tre_rms_um is not None:  # a site's trial is judged at its site (issue 23)
            return not self.site_within_floor
        if self.undetermined and not all(u["holds"] for u in self.undetermined):
            return True  # a bound that the truth breaks is a false verdict too
        e = np.asarray(self._judged_error(), dtype=np.float64)
        tol_t, tol_r = self.tolerances
        return bool(
            np.linalg.norm(e[:3]) > FALSE_SUCCESS_FACTOR * tol_t
            or np.linalg.norm(e[3:]) > FALSE_SUCCESS_FACTOR * tol_r
        )

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self) | {
            "false_converged": self.false_converged,
            "bound_holds": self.bound_holds,
        }
        if self.site_tre_rms_um is not None:
            out["site_within_floor"] = self.site_within_floor
        return out


def summarize(results: Sequence[TrialResult]) -> dict[str, Any]:
    """Overall mean ± std of the per-trial means of absolute components (as the paper)."""

    def per_trial(key: str, part: slice) -> np.ndarray:
        return np.array([np.mean(np.abs(getattr(r, key)[part])) for r in results])

    t_true, r_true = (
        per_trial("final_true_error", slice(0, 3)),
        per_trial("final_true_error", slice(3, 6)),
    )
    t_feat, r_feat = (
        per_trial("final_feature_error", slice(0, 3)),
        per_trial("final_feature_error", slice(3, 6)),
    )
    return {
        "true_t_mean_mm": float(np.mean(t_true)),
        "true_t_std_mm": float(np.std(t_true)),
        "true_r_mean_deg": float(np.mean(r_true)),
        "true_r_std_deg": float(np.std(r_true)),
        "feature_t_mean_mm": float(np.mean(t_feat)),
        "feature_r_mean_deg": float(np.mean(r_feat)),
        "converged": int(sum(r.converged for r in results)),
        "settled": int(sum(r.state == "settled" for r in results)),
        "bound_coverage": bound_coverage(results),
        "false_converged": int(sum(r.false_converged for r in results)),
        "converged_within_3x_tolerance": int(
            sum(r.converged and not r.false_converged for r in results)
        ),
        "trials": len(results),
        # Trials whose cover the operator tilted (a tilt_cover remedy followed), and how they ended.
        "cover_tilted": {
            s: int(sum(bool(r.cover_tilts) and r.state == s for r in results))
            for s in ("converged", "settled", "failed")
        },
        # The worst true error of a converged trial: the figure an accuracy bound is read off.
        "converged_max_true_t_um": stat(
            np.max,
            [1000 * float(np.linalg.norm(r.final_true_error[:3])) for r in results if r.converged],
        ),
        "converged_max_true_r_deg": stat(
            np.max, [float(np.linalg.norm(r.final_true_error[3:])) for r in results if r.converged]
        ),
        "max_iterations": int(max((r.iterations for r in results), default=0)),
        "median_rig_time_s": stat(np.median, [r.rig_time_s for r in results]),
        "min_rig_time_s": stat(np.min, [r.rig_time_s for r in results]),
        "max_rig_time_s": stat(np.max, [r.rig_time_s for r in results]),
        "total_compute_s": float(sum(r.wall_s for r in results)),
        **median_breakdown(results),
    }


def bound_coverage(results: Sequence[TrialResult]) -> dict[str, Any]:
    """How often the truth lay within the reported 95 % bound: trials with a bound and a
    rigid truth, those where it held, and their share (None: no trial had one); apart, the
    trials whose material moved (no rigid truth: ``rigid_truth``) and where it held there."""
    held = [r.bound_holds for r in results if r.bound_holds is not None and r.rigid_truth]
    moved = [r.bound_holds for r in results if r.bound_holds is not None and not r.rigid_truth]
    return {
        "trials_with_bound": len(held),
        "held": int(sum(held)),
        "share": sum(held) / len(held) if held else None,
        "moved_material_trials": len(moved),
        "moved_material_held": int(sum(moved)),
    }
