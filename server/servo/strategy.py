"""The ``fast`` strategy beside the paper's (issue 11): coarse scans while far, dead-beat steps
while the estimate is trusted, and a verdict only from scans on the reference's own pattern.

What a pathologist waits for is rig time: on the paper's scanner a full C-scan is 2.37 s and
the paper's law, with λr Δt ≈ 0.17, needs 20–47 of them. ``fast`` changes three things and
keeps the law's form (eq. 12, ``v = λ L⁻¹ e``), its frames and its safety bounds:

1. **Pattern.** While the error is above ``coarse_t_mm``/``coarse_r_deg`` a scan takes the
   coarsest pattern the scanner offers (4x fewer A-scans per axis: 16x less time); then the
   reference's pattern. The pose of a coarser cloud is estimated against the same reference
   (PCA frames and ICP on physical points do not depend on the grid). Where the scanner
   takes regions (``regions``), the reference's pattern is scanned as a *window* of its own
   grid around where the step takes the last cloud (``region_margin_mm``, along x with a
   strip of plate, ``region_plate_margin_mm``: the same A-scans
   over the sample, a fraction of the full scan's time), and windows take over from the
   coarse pattern as soon as the error is within 10x the coarse thresholds (0.1 mm, 1°), or
   within 100x (1 mm, 10°) after a whole dead-beat step (``reach_after_whole_step``): a
   window costs about what a coarse scan does, at the reference's resolution. A coarse look
   only steers, so it is taken as the travel ends, the platform still ringing
   (``steers_next``); a scan on the reference's grid is taken settled.
2. **Gain.** λΔt = ``step_fraction`` (default 1: dead-beat) on both components while the
   estimate is trusted (for ``pca+icp``: the registration's fitness at least
   ``min_fitness``), ``changed_step_fraction`` (0.5) while the sample is flagged changed;
   otherwise the request's gains. The step is still saturated by the rig's largest step
   and the envelope, not by the hexapod's speed times Δt (``MoveLimiter.paced``: a move
   takes its own travel time).
3. **Verdict.** Converged only when ``n_verify`` consecutive accepted estimates *on the
   reference's grid* have error norms within tolerance (each, not a mean), **the last one a
   full scan of the reference's pattern** or a window that carries its evidence: a coarse
   scan never earns a verdict, nor do windows alone (the full field shows what a window
   would not: a sample that moved on its mount, a part beyond the window), except a window
   with the whole sample as the reference saw it inside, the run's last full-field look
   showing nothing beyond it and the sample not moved on its mount (``whole_view``,
   ``window_verdict``). The series' first scan may be one beyond tolerance (within
   ``near_within``) whose step leaves its error within half of it at the rig's calibration
   bound (``step_credit``): the scan after it, at the pose the step made, is the independent
   check. Failed when the reference's grid has been scanned
   ``max_verify`` times without that (the estimate noise at that resolution exceeds the
   tolerance), or when the error norm grows ``k_grow`` scans in a row on one pattern, to 3x.

**Stability** (SPEC §3's argument with λΔt = f). With the calibration's rotation error δ
the per-step error map is ``e ← (I − f R_δ) e``; its spectral radius is
``|1 − f e^{iδ}| = √(1 − 2f cos δ + f²)``, which for f = 1 is ``2 sin(δ/2)``: 0.035 for the
rig's bound δ = 2°, so dead-beat contracts the error 28x a step even miscalibrated. The rig's
margin (``SafetyEnvelope.max_gain_step``, λΔt ≤ cos δ + √(ρ² − sin² δ)) holds for any f ≤ 1.
Saturation only shortens a step along its own direction (a factor in (0, 1]): still within
the margin. Noise: dead-beat passes one estimate's noise into the pose (no averaging); the
verdict's ``n_verify`` scans on the reference pattern are what guard against a lucky one.
The windows' placement is ``fast_windows``'s, the held scans' verdict ``fast_held``'s.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from server.devices.presets import RegionPattern, ScanPreset
from server.estimation.free_reading import FreeReading
from server.geometry.transforms import FloatArray
from server.servo.fast_held import HeldScans
from server.servo.fast_params import FastParams
from server.servo.fast_windows import Windows, ascans
from server.servo.fast_words import series_words, stalled_words
from server.servo.step_credit import StepLeft, step_left

__all__ = ["FastParams", "FastPlan", "FastStatus", "Strategy", "ascans"]  # FastParams: its settings

Strategy = Literal["paper", "fast"]
FastStatus = Literal["running", "converged", "stalled", "diverging"]


class FastPlan:
    """Which pattern to scan next, how large a step, and the verdict, for one run."""

    def __init__(
        self,
        *,
        patterns: tuple[ScanPreset, ...],
        reference_pattern: ScanPreset,
        tol_t_mm: float,
        tol_r_deg: float,
        params: FastParams = FastParams(),
        regions: bool = False,
        calibration: tuple[float, float] = (2.0, 0.5),
    ) -> None:
        """``regions``: the scanner takes windows of the reference's grid (``RegionPattern``);
        ``calibration``: the rig's bound on its hand-eye estimate's error (deg, mm), what a
        step may leave of the error it corrects (``step_credit``)."""
        others = [
            p
            for p in patterns
            if p != reference_pattern and max(p.voxel_size_um[:2]) <= params.max_coarse_pitch_um
        ]
        # The coarsest: fewest A-scans (the only thing that costs rig time).
        self.coarse = min(others, key=ascans, default=None)
        self.reference_pattern = reference_pattern
        self.tol = (tol_t_mm, tol_r_deg)
        self.params = params
        self._next: ScanPreset = self.coarse or reference_pattern
        self._verifying = self.coarse is None
        """On the reference's pattern, earning the verdict (after the coarse scans)."""
        self._within = 0
        self._near = False
        """The last scan judged was on the reference's grid within ``near_within``."""
        self._windows_in_series = 0
        self._verify_scans = 0
        # Reference-pattern scans count toward ``max_verify`` once the verification began:
        # after the coarse scans; without a coarse pattern (the reference's is scanned from
        # the start) from the first scan near the goal, so the approach does not use them up.
        self._near_seen = self.coarse is not None
        self._grow = 0
        self._last: tuple[str, float] | None = None
        self._coarse_best = math.inf
        self._grow_from = math.inf
        self._coarse_idle = 0
        self._held = HeldScans(params=params, tol=self.tol)
        self._windows = Windows(
            reference_pattern=reference_pattern,
            params=params,
            enabled=regions and params.regions and not params.hold_to_verify,
        )
        self._reaching = False
        """The next window is chosen from a coarse look beyond 10x the coarse thresholds, if
        its step is whole (``stepped`` confirms it or takes the coarse look again)."""
        self._whole = False
        """The last scan was a window that carries a full scan's evidence (``whole_view``)."""
        self._free: FreeReading | None = None
        """The last judged estimate's undetermined DoF (issue 24): left out of the tolerance
        test, named in the verdict with their bound."""
        self.hold = False
        """After the last ``update``: keep the platform still for the next scan."""
        self._calibration = calibration
        self._credit: tuple[float, float, bool] | None = None
        """(|t| mm, |θu| deg, full) of the last judged scan, beyond tolerance and within
        ``near_within``: its step may start the verdict's series (``stepped``)."""
        self._left: StepLeft | None = None
        """What the step of the scan that started the series left of its error (None: the
        series' first scan was within tolerance itself)."""
        self.why = ""

    def pattern(self) -> ScanPreset:
        """The pattern of the next acquisition."""
        return self._next

    def take_full(self) -> None:
        """The next scan is the reference's full pattern (a verdict's evidence: a series'
        last scan, or the one a still series' mean ends with, ``servo.pooled``)."""
        self._next = self.reference_pattern

    def steers_next(self) -> bool:
        """Whether the next scan only steers: a coarse look, which never enters the verdict's
        series (nor a window's placement), so that it may be taken while the platform still
        rings from the move before it; a scan on the reference's grid is taken settled."""
        return self.coarse is not None and self._next == self.coarse

    def stepped(
        self,
        *,
        whole: bool,
        points_after_mm: npt.ArrayLike,
        shares: tuple[float, float] | None = None,
    ) -> None:
        """The step after the last ``update`` is known: ``whole`` (dead-beat, not shortened) or
        not, the share of the error it corrects (``shares``: translation, rotation; None: gains
        that are not a share, as an adaptive one's), and where it takes the judged cloud
        (``points_after_mm``, oct frame). The next window goes there; a window chosen from a
        look beyond 10x the coarse thresholds (``reach_after_whole_step``) stands only after a
        whole step, and only where one is worth it: else the coarse look again. A scan on the
        reference's grid beyond tolerance whose step leaves its error within
        ``step_credit_share`` of it at the rig's calibration bound (``step_credit``) starts the
        verdict's series: the next scan, an independent one at the pose the step made, may end
        it. That scan stays the one ``update`` chose, a window where there is one, even after a
        window that could not stand for a full scan (placed from a coarse cloud, where the next
        is placed from its own); only one that can, or the full pattern, ends the series."""
        reaching, self._reaching = self._reaching, False
        credit, self._credit = self._credit, None
        if credit is not None and shares is not None:
            left = step_left(
                *credit[:2],
                shares=shares,
                calibration=self._calibration,
                repeatability_mm=self.params.repeatability_mm,
            )
            if left.within(self.tol, share=self.params.step_credit_share):
                self._within, self._windows_in_series, self._left = 1, int(not credit[2]), left
        if self.is_window(self._next):
            self.see(points_after_mm)
            self._next = self._windows.next or self.reference_pattern
        if reaching and (not whole or self._windows.next is None) and self.coarse is not None:
            self._verifying, self._next = False, self.coarse

    def see(self, points_mm: npt.ArrayLike) -> None:
        """The cloud of the last accepted estimate (oct frame): where the next window goes."""
        self._windows.see(points_mm)

    @property
    def window(self) -> RegionPattern | None:
        """The window the plan takes next near the goal (None: the full pattern)."""
        return self._windows.next if self._windows.enabled else None

    def is_window(self, pattern: ScanPreset | None) -> bool:
        """Whether ``pattern`` is a window of the reference's grid (not the grid itself)."""
        return self._windows.is_window(pattern)

    def window_cut(self, *, for_good: bool = False) -> None:
        """The last window's cloud touched its border (the sample reaches beyond it): its
        estimate is not used (no measurement: the verdict's series goes on) and the next scan
        is the full pattern, whose cloud, all of the sample at its resolution, places the
        next window (a coarse cloud misses thin parts: the degraded fly's window from one
        was cut). After ``max_window_cuts`` (or one ``for_good``) no window is taken again."""
        self._windows.cut(for_good=for_good)
        if self._next != self.coarse:
            self._next = self.reference_pattern

    def step_fraction(self, *, icp_fitness: float | None, changed: bool) -> float | None:
        """λΔt for the step after the scan about to be judged: the strategy's while the
        estimate is trusted, a damped one for a sample flagged changed or near the goal (the
        scan before within ``near_within`` tolerances on the reference's grid: then this
        scan's error, however large it reads, is mostly its noise), else None (the request's
        own gains: a poor fit)."""
        if icp_fitness is not None and icp_fitness < self.params.min_fitness:
            return None
        f = self.params.changed_step_fraction if changed else self.params.step_fraction
        if self._near:
            f = min(f, self.params.near_step_fraction)
        return f

    def held_mean_error(self) -> FloatArray | None:
        """The feature error the step after the last ``update`` follows when that update ended
        a hold: the mean over the scans held at rest; None: the scan's own."""
        return self._held.step

    def update(
        self,
        error: npt.ArrayLike,
        *,
        pattern: ScanPreset,
        step_scale: float = 1.0,
        feature_error: npt.ArrayLike | None = None,
        free: FreeReading | None = None,
        whole_view: bool = False,
    ) -> FastStatus:
        """Judge an accepted estimate's error (t mm x3, θu deg x3) taken on ``pattern``, and
        choose the next pattern and whether to hold (``hold``). ``step_scale``: the factor the
        step before it was shortened by (speed, largest step, envelope): a shortened step
        cannot halve the error, so it does not count against the coarse pattern's patience.
        ``feature_error``: the control's error of the same scan (the law's e), averaged with
        the pose error over the scans held at rest. ``free``: the estimate's DoF its
        reference's shape leaves undetermined (``observability``): the tolerances judge the
        rest, and a verdict names them with their bound. ``whole_view``: a window that carries
        the evidence of a full scan (``whole_view.window_problem``): it may end the series."""
        self._free, self._credit = free, None
        e = np.asarray(error, dtype=np.float64)
        e_feature = e if feature_error is None else np.asarray(feature_error, dtype=np.float64)
        self.hold, self._held.step = False, None
        t_mm, r_deg, norm = self._norms(e)
        full = pattern == self.reference_pattern
        on_reference = full or self.is_window(pattern)  # the reference's grid
        self._whole = self.params.window_verdict and whole_view and self.is_window(pattern)
        self._near = on_reference and self._verifying and norm <= self.params.near_within
        far = t_mm > self.params.coarse_t_mm or r_deg > self.params.coarse_r_deg
        # One resolution, one series: a window and the full pattern are the reference's grid.
        grid = self.reference_pattern.name if on_reference else pattern.name
        if self._diverging(grid, norm):
            self.why = (
                f"the error grew {self._grow} scans in a row on the {grid} pattern "
                f"({t_mm * 1000:.1f} µm, {r_deg:.3f}° now)"
            )
            return "diverging"
        if on_reference and self._verifying:
            self._near_seen = self._near_seen or not far
            self._verify_scans += 1 if self._near_seen else 0
            status = self._verdict(e, e_feature, pattern, full=full, errors=(t_mm, r_deg, norm))
            if status is not None:
                return status
        else:
            self._within = self._windows_in_series = 0  # a coarse scan breaks the series
            self._left = None
            self._held.clear()
        if pattern == self.coarse:
            if norm < 0.5 * self._coarse_best:
                self._coarse_best, self._coarse_idle = norm, 0
            elif step_scale >= 1.0:
                self._coarse_idle += 1
        self._choose_phase(t_mm=t_mm, r_deg=r_deg, far=far)
        self._next = self._next_pattern()
        return "running"

    def _diverging(self, grid: str, norm: float) -> bool:
        """Whether the error norm has grown ``k_grow`` scans in a row on one grid *and* to 3x
        where the growth began: noise alone grows four times in a row once in 120 runs, and
        hardly triples a settled error; a real divergence (|1 - λΔt e^{iδ}| > 1) grows
        geometrically."""
        if self._last is not None and self._last[0] == grid and norm > self._last[1]:
            self._grow += 1
        else:
            self._grow, self._grow_from = 0, norm
        self._last = (grid, norm)
        return self._grow >= self.params.k_grow and norm > 3.0 * self._grow_from

    def _verdict(
        self,
        e: FloatArray,
        e_feature: FloatArray,
        pattern: ScanPreset,
        *,
        full: bool,
        errors: tuple[float, float, float],
    ) -> FastStatus | None:
        """A scan on the reference's grid while verifying: converged when the series earns
        it (each scan within tolerance, the last a full one; or the held scans' mean), stalled
        once ``max_verify`` scans did not; None: neither yet. ``errors``: ``_norms``'s."""
        t_mm, r_deg, norm = errors
        if self.params.hold_to_verify:
            why, self.hold = self._held.judge(
                e, e_feature, norm=norm, pattern=pattern, norms=self._norms
            )
            if why is not None:
                self.why = why
                return "converged"
        else:
            self._within = self._within + 1 if norm <= 1.0 else 0
            if self._within >= self.params.n_verify and (full or self._whole):
                self.why = series_words(
                    pattern_name=pattern.name,
                    within=self._within,
                    windows=self._windows_in_series,
                    whole=self._whole,
                    left=self._left,
                    tol=self.tol,
                    last=(t_mm, r_deg),
                )
                if self._free is not None:
                    self.why += f" on the DoF the shape tells; {self._free.words()}"
                return "converged"
            self._windows_in_series = self._windows_in_series + (not full) if self._within else 0
            if not self._within:
                self._left = None
                if self.params.step_credit and norm <= self.params.near_within:
                    self._credit = (t_mm, r_deg, full)  # its step may start the series
        if self._verify_scans >= self.params.max_verify:
            criterion = (
                f"a mean of {self.params.n_verify}-{self.params.max_held} scans at rest"
                if self.params.hold_to_verify
                else f"{self.params.n_verify} in a row"
            )
            self.why = stalled_words(
                scans=self._verify_scans,
                criterion=criterion,
                regions=self._windows.enabled,
                tol=self.tol,
                last=(t_mm, r_deg),
            )
            self.hold = False
            return "stalled"
        return None

    def _choose_phase(self, *, t_mm: float, r_deg: float, far: bool) -> None:
        """Coarse scans or the reference's grid next. Beyond 10x the coarse thresholds the
        sample is far: coarse scans (again, if it moved on the mount). Within them a window
        of the reference's grid takes over from the coarse pattern at once, where there is
        one: it costs about as little, and its full resolution ends the coarse estimate's
        scatter (the ant's: 0.5-1° on 80 µm A-scans, which dead-beat steps passed on whole);
        its 0.4 mm margin holds the steps from there."""
        lost = t_mm > 10 * self.params.coarse_t_mm or r_deg > 10 * self.params.coarse_r_deg
        self._reaching = False
        reach = self.params.reach_after_whole_step
        beyond = t_mm > reach * self.params.coarse_t_mm or r_deg > reach * self.params.coarse_r_deg
        if self._verifying:
            if lost and self.coarse is not None:
                self._verifying, self._coarse_best, self._coarse_idle = False, math.inf, 0
        else:
            coarse_done = self._coarse_idle >= self.params.coarse_patience
            windowed = self._windows.next is not None and not beyond
            self._verifying = not far or self.coarse is None or coarse_done or windowed
            self._reaching = lost and windowed and not (coarse_done or not far)

    def _next_pattern(self) -> ScanPreset:
        """The coarse pattern while far; near the goal the reference's, as a window while the
        verdict's series still needs more than its last (full) scan."""
        if not self._verifying and self.coarse is not None:  # (never verifying without one)
            return self.coarse
        last_of_series = self._within >= self.params.n_verify - 1
        # The series' last scan is a window again only where the last window carried a full
        # scan's evidence (``whole_view``); else the full pattern.
        if self._windows.next is None or (last_of_series and not self._whole):
            return self.reference_pattern
        return self._windows.next

    def _norms(self, error: FloatArray) -> tuple[float, float, float]:
        """(|t| mm, |θu| deg, the larger of the two in tolerances) of a pose error, without
        the parts its reference leaves undetermined (``update``'s ``free``)."""
        if self._free is not None:
            error, _ = self._free.observability.split(error)
        t_mm, r_deg = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
        return t_mm, r_deg, max(t_mm / self.tol[0], r_deg / self.tol[1])
