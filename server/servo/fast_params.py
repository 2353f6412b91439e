"""The ``fast`` strategy's settings (``strategy.FastPlan`` runs them; the module docstring of
``strategy`` says what the strategy does), in a module of their own: a run's parameters
(``params.ServoParams``) carry them, and the plan reads them."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class FastParams:
    """The ``fast`` strategy's settings (the defaults are the product's)."""

    step_fraction: float = 1.0
    """λΔt while the estimate is trusted (1: dead-beat; ≤ 1 keeps the rig's margin)."""
    changed_step_fraction: float = 0.5
    """λΔt while the sample is flagged changed (and the fit good): a damped step, which
    averages the estimate's scatter over the last scans (its variance x f/(2-f): a third at
    0.5) instead of passing it on whole. Not the request's gains: with the paper's λr Δt of
    ~0.17 the rotation of a sample flagged changed from its first scan (cut by 20 %) was
    still 0.2-0.36° off after the verdict's 8 scans and the job failed as "stalled". Also
    after a coarse look: a whole step there saved a coarse look on the paper's flies but took
    the artefacts set's ant (test 11) to a pose it reads 0.06° low, converged 0.08° off."""
    near_step_fraction: float = 0.5
    """λΔt for the step after a scan on the reference's grid within ``near_within``
    tolerances (the next scan's error is then mostly its noise): a damped step averages the
    estimate's scatter over the last scans (its variance x f/(2-f): a third at 0.5) instead
    of passing it on whole, as dead-beat does. Measured on the ants (full preset, ``rig``,
    fast, tests 8 and 9, five seeds each): 7/10 converged (9/10 in a variant that also
    damped after a near coarse scan), none beyond 3x the tolerance, against 3/10
    dead-beat; the branch and flies (tests 1, 4, 10, three seeds) 9/9 either way. Farther
    from the goal dead-beat stays: it contracts a real error 28x a step. 0.3 was worse
    (6/10: the damped steps used up the verification's scans)."""
    near_within: float = 3.0
    """Tolerances (the larger of the two ratios) within which ``near_step_fraction`` holds."""
    coarse_t_mm: float = 0.01
    """The coarse pattern while the translation error norm is above this …"""
    coarse_r_deg: float = 0.1
    """… or the rotation error norm above this; then the reference's pattern. Twice the fast
    tolerance: the coarse pattern's estimate is good to about 0.01–0.02° (pca+icp, rig
    realism, 80 µm pitch), so the first full scan usually starts the verdict's series."""
    n_verify: int = 2
    """Reference-pattern estimates that make the verdict: with ``hold_to_verify``, at least
    this many scans of the platform at rest whose mean error is within tolerance; without,
    this many consecutive ones each within it."""
    hold_to_verify: bool = False
    """Near the goal, hold the platform still between reference-pattern scans (up to
    ``max_held``) and judge and step by their mean: scans of one still pose measure the same
    error, their mean has 1/√k of one scan's noise. In a model with the ant's roll scatter
    (0.07° a scan, half preset) it raised the runs that earn a 0.05° verdict within eight
    scans from 0.47 to 0.89. Measured, it did not pay: the paper's trials at ``rig``, fast,
    pca+icp, 9/10 with it and without at both presets (the ant that fails scatters by ~0.1°
    a scan at rest in the loop, beyond what three scans average away), the changed set 11/12
    against 12/12 (half), and at the full preset its verdicts came at poses 0.003-0.036° off
    against 0.001-0.009° without, median rig time 13.9 s against 12.2 s: holding keeps the
    pose the coarse scans left, while a dead-beat step after each full scan corrects it
    with the full pattern's estimate. Off by default; a request may ask for it."""
    max_held: int = 3
    """Scans at rest after which the platform steps by their mean (when they did not earn
    the verdict)."""
    hold_within: float = 3.0
    """A scan beyond this many tolerances is not held: the platform steps by it at once
    (the error is real, or the scan an outlier that the mean must not absorb)."""
    step_credit: bool = True
    """A scan on the reference's grid beyond tolerance (within ``near_within``) whose step leaves
    its error within ``step_credit_share`` of it at the rig's calibration bound
    (``step_credit``: 0.035 of it for a dead-beat step at 2°, plus the turn times the pivot's
    0.5 mm and the hexapod's repeatability) starts the verdict's series: with ``n_verify`` 2 the
    next scan ends it where it is within tolerance itself. Two independent full-resolution
    estimates then place the final pose within tolerance, as two scans each within it do,
    without the scan that only confirms what the step did (issue 27: one window fewer, ~0.4 s,
    in the paper's branch and flies at the full preset, whose first window reads 1.2-1.9
    tolerances off)."""
    step_credit_share: float = 0.5
    """What the step leaves must be within this share of the tolerance for ``step_credit``:
    the credited scan's own estimate error is not in it (the next scan checks it), so it
    keeps a margin for it. A damped step leaves half the error: from 1.2 tolerances it would
    start a series that ended 3.3 µm off (the paper's fly 4, full preset, tolerance 5 µm);
    a dead-beat one from the first window leaves 0.2-0.35 of it."""
    repeatability_mm: float = 0.0005
    """The hexapod's repeatability (SF-3000 BS: ±0.5 µm), what any step may leave
    (``step_credit``)."""
    max_verify: int = 8
    """Reference-pattern scans near the goal (within the coarse thresholds) without a verdict
    after which the job fails."""
    k_grow: int = 4
    """Scans in a row on one pattern with a growing error norm, to 3x where the growth began,
    that fail the job (diverging)."""
    min_fitness: float = 0.8
    """ICP fitness under which the estimate is not trusted with a dead-beat step."""
    coarse_patience: int = 3
    """Coarse scans after a whole (unshortened) step that do not halve the best coarse error,
    after which the reference's pattern is taken anyway (the coarse estimate has reached its
    noise floor)."""
    bring_in_beyond_mm: float = 0.1
    """A cloud that touches the field of view's border farther than this from the reference's
    centroid is brought into view by a translation; nearer, the view is the reference's own
    (whose cloud may touch the border as well) and the estimate is used as it is."""
    regions: bool = True
    """Within 10x the coarse thresholds, scan windows of the reference's grid around the
    sample where the scanner takes regions (``interfaces.takes_regions``); the verdict's last
    scan stays a full one."""
    region_margin_mm: float = 0.4
    """A window covers the last cloud's lateral extent and this much around it: three times
    the largest step a window is taken after (from within 0.1 mm and 1°: 1° at 1.5 mm from
    the centre is 26 µm), room for a part the last cloud missed to show."""
    region_plate_margin_mm: float = 0.2
    """Along the B-scans (x) a window reaches this much farther still, so that each B-scan
    holds a strip of the platform's plate beside the sample: the table's axial motion is
    read off it per B-scan and taken off (``estimation.plate_motion``: a window with under
    80 % of its B-scans holding 8 plate A-scans is not corrected at all). A platform tilted
    13° to hold the ant's put-back (paper test 8) leaves the plate out of the depth range on
    one side: at 0.4 mm 65 % of the window's B-scans read it, none was corrected and the
    ant's roll scattered by 0.057° (std, 8 still windows); at 0.6 mm all read it, 0.016°
    (full scans: 0.005°). Along x, not y: 12 % more A-scans a B-scan, not more B-scans."""
    reach_after_whole_step: float = 100.0
    """A coarse look within this many coarse thresholds (1 mm, 10°: every whole step within
    the rig's default largest step, 1 mm and 5°) whose step is whole (dead-beat and not
    shortened) is followed by a window, placed where the step takes the look's cloud, not by
    a second coarse look: the step leaves about 2 sin(δ/2) of the error (0.035 at the rig's
    2° bound: 35 µm and 0.35° from 1 mm and 10°, and the hand-eye offset of 0.5 mm times the
    turn: 44 µm at 5°) plus the look's scatter, well within the window's 0.4 mm margin. At
    50x (0.5 mm, 5°) the paper's branch and flies (tests 1, 3, 4, 7, full preset) took a
    second coarse look after a whole step of 0.53-0.88 mm, which left them 10-14 µm off: a
    look, its compute and a settled move more than needed (issue 27). A step that is
    shortened or damped, or a window not worth it, keeps the coarse look."""
    window_verdict: bool = True
    """The verdict's last scan may be a window instead of the full pattern where the window
    carries the full scan's evidence (``whole_view``: the whole sample inside it, the run's
    last full-field look showing nothing beyond it and the sample not moved on its mount,
    the platform's plate read): 0.3 s instead of the full scan's 2.37 s (paper, full)."""
    max_window_cuts: int = 2
    """Windows whose cloud touched their border after which the run takes none again."""
    region_max_share: float = 0.5
    """A window with more than this share of the full pattern's A-scans is not worth it: the
    full pattern is scanned."""
    max_coarse_pitch_um: float = 85.0
    """The coarse pattern is the one with the fewest A-scans whose lateral pitch stays within
    this (the segmentation's opening and the ICP's matches need a few A-scans per feature)."""

    def __post_init__(self) -> None:
        for name in ("step_fraction", "changed_step_fraction", "near_step_fraction"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], not {getattr(self, name)}")
        if not 0.0 < self.step_credit_share <= 1.0:
            raise ValueError(f"step_credit_share must be in (0, 1], not {self.step_credit_share}")
        if self.n_verify < 1 or self.max_verify < self.n_verify:
            raise ValueError("need 1 <= n_verify <= max_verify")
        if self.hold_to_verify and not self.n_verify <= self.max_held <= self.max_verify:
            raise ValueError("need n_verify <= max_held <= max_verify")
