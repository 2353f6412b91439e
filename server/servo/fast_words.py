"""The ``fast`` plan's verdicts in words (``strategy.FastPlan``): why a series of scans on the
reference's grid converged, and why the verification stalled."""

from __future__ import annotations

from server.servo.step_credit import StepLeft

#: What ``stalled_words`` blames the stall on: the estimate's noise at the reference's grid
#: (``limit_cut`` says otherwise where the robot's limits cut the stall's steps).
NOISIER_WORDS = ": the estimate at this pattern is noisier than the tolerance"


def series_words(
    *,
    pattern_name: str,
    within: int,
    windows: int,
    whole: bool,
    left: StepLeft | None,
    tol: tuple[float, float],
    last: tuple[float, float],
) -> str:
    """Why a series converged: ``within`` scans on the reference's grid (``windows`` of them
    before the last on windows; ``whole``: the last a window that carries a full scan's
    evidence), the first by what its step ``left`` where it was beyond tolerance itself;
    ``tol`` and the ``last`` scan's norms (mm, deg)."""
    on_windows = (
        ""
        if not windows
        else "; the one before on a window of it"
        if windows == 1
        else f"; the {windows} before on windows of it"
    )
    if whole:  # the last one a window that carries a full scan's evidence
        on_windows = (
            "; the last on a window of it with the whole sample inside and the full "
            "field's look showing nothing beyond it"
        )
    # The series' first scan by what its step left (``FastPlan.stepped``): count the rest.
    n = within if left is None else within - 1
    scans = f"{n} consecutive scans" if left is None else f"{n} scan{'s' if n > 1 else ''}"
    words = (
        f"{scans} on the reference's pattern ({pattern_name}{on_windows}) within "
        f"{tol[0] * 1000:g} µm and {tol[1]:g}° (last: {last[0] * 1000:.1f} µm, {last[1]:.3f}°)"
    )
    return words if left is None else f"{words} after {left.words()}"


def stalled_words(
    *,
    scans: int,
    criterion: str,
    regions: bool,
    tol: tuple[float, float],
    last: tuple[float, float],
) -> str:
    """Why the verification stalled: ``scans`` on the reference's grid without the series'
    ``criterion`` within ``tol``; the ``last`` scan's norms (mm, deg)."""
    scanned = "grid (full scans and windows)" if regions else "pattern"
    return (
        f"{scans} scans on the reference's {scanned} without {criterion} within "
        f"{tol[0] * 1000:g} µm and {tol[1]:g}° (last: {last[0] * 1000:.1f} µm, "
        f"{last[1]:.3f}°){NOISIER_WORDS}"
    )
