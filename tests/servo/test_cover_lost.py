"""A cover over the sample seen earlier in a run and not in a scan near the goal (issue 21,
point 3): that scan is not used, in words (its refraction would go uncorrected: the soak's
ant under a coverslip tilted 1.8° 'converged' 78 µm off once its faces no longer showed)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from server.estimation.artefacts import ArtefactReport, Interface
from server.servo.judge import cover_problem

COVERSLIP = Interface(
    kind="coverslip",
    depth_mm=1.09,
    tilt_deg=2.1,
    share=1.0,
    refractive_index=1.52,
    thickness_mm=0.15,
    corrected=True,
)
DISH = Interface(kind="dish", depth_mm=2.8, tilt_deg=0.3, share=0.9)


def _estimate(
    *interfaces: Interface,
    matched: bool = True,
    shift_um: float | None = None,
    layer_um: float | None = None,
    T_oct_sample: np.ndarray | None = None,
) -> SimpleNamespace:
    """An estimate's stand-in; ``layer_um``: an unseen glass's delay the estimator took off
    (``estimation.unseen_layer``)."""
    return SimpleNamespace(
        T_oct_sample=np.eye(4) if T_oct_sample is None else T_oct_sample,
        artefacts=ArtefactReport(interfaces=tuple(interfaces)),
        quality=SimpleNamespace(
            matched=matched, platform_shift_um=shift_um, unseen_layer_um=layer_um
        ),
    )


def test_a_cover_seen_then_not_seen_near_the_goal_is_a_scan_not_used() -> None:
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    assert cover_problem(run, _estimate(COVERSLIP), on_reference_grid=False) is None
    assert run.cover == COVERSLIP
    # a coarse scan that misses it is not judged by it; one on the reference's grid is
    assert cover_problem(run, _estimate(), on_reference_grid=False) is None
    words = cover_problem(run, _estimate(), on_reference_grid=True)
    assert words is not None and "coverslip" in words and "1.09 mm" in words
    assert "uncorrected" in words and "Remedy" in words
    # seen again: used again
    assert cover_problem(run, _estimate(COVERSLIP), on_reference_grid=True) is None


def test_a_run_without_a_cover_over_the_sample_is_not_judged_by_one() -> None:
    """A glass dish is under the sample (no refraction above it), and a run that never saw a
    cover has nothing to miss."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    assert cover_problem(run, _estimate(DISH), on_reference_grid=True) is None
    assert run.cover is None
    assert cover_problem(run, _estimate(), on_reference_grid=True) is None


def test_a_platform_deeper_than_at_the_reference_with_no_cover_seen_is_a_scan_not_used() -> None:
    """An unseen cover (issue 21): the platform reads as much deeper as the sample beneath the
    layer (+70-75 µm under a coverslip tilted 5°, −30 to +26 µm without a cover: the
    artefacts set and a soak at ``rig``); a dish seen in the run explains it (the platform
    seen through its glass)."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    assert cover_problem(run, _estimate(shift_um=20.0), on_reference_grid=True) is None
    assert cover_problem(run, _estimate(shift_um=-40.0), on_reference_grid=True) is None
    assert cover_problem(run, _estimate(shift_um=74.0), on_reference_grid=False) is None
    # Within a glass's delay the estimator took it off (``unseen_layer``): the scan is used.
    glass = _estimate(shift_um=74.0, layer_um=74.0)
    assert cover_problem(run, glass, on_reference_grid=True) is None
    # Beyond it (a liquid, a thick window), or not taken off, it is not.
    for shift in (74.0, 260.0):
        words = cover_problem(run, _estimate(shift_um=shift), on_reference_grid=True)
        assert words is not None and f"{shift:.0f} µm deeper" in words and "Remedy" in words
        assert "coverslip" in words and "liquid" in words and "2-3°" in words
    assert (
        cover_problem(run, _estimate(shift_um=260.0, matched=False), on_reference_grid=True) is None
    )
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    assert cover_problem(run, _estimate(DISH), on_reference_grid=False) is None
    assert run.floor == DISH
    assert cover_problem(run, _estimate(shift_um=89.0), on_reference_grid=True) is None


def test_a_lost_coverslip_whose_delay_the_platform_measures_is_used_if_the_two_agree() -> None:
    """A coverslip seen earlier in the run (150 µm of glass) and lost as the robot turned
    the sample: the estimator took the platform's shift off as an unseen glass's delay. The
    glass seen earlier predicts (n − 1)·t / cos θ, 78 µm near the beam: a shift that agrees
    is that glass, one that does not is refused in words (another layer, or a misread)."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    seen = dataclasses.replace(COVERSLIP, normal=(0.0, math.sin(0.07), math.cos(0.07)))
    assert cover_problem(run, _estimate(seen), on_reference_grid=True) is None
    assert run.cover == seen
    turned = np.eye(4)  # the sample turned by 20° about x since: the glass 16° off the beam
    turned[:3, :3] = Rotation.from_euler("x", 20.0, degrees=True).as_matrix()
    expected = 0.52 * 150.0 / math.cos(math.radians(20.0) - 0.07)
    agrees = _estimate(shift_um=expected + 4.0, layer_um=expected + 4.0, T_oct_sample=turned)
    assert cover_problem(run, agrees, on_reference_grid=True) is None
    off = _estimate(shift_um=expected + 25.0, layer_um=expected + 25.0, T_oct_sample=turned)
    words = cover_problem(run, off, on_reference_grid=True)
    assert words is not None and f"{expected:.0f} µm" in words and "Remedy" in words
    assert "seen earlier in this run" in words  # the loop's further-tilt remedy follows
    # a liquid lost: its delay is not a glass's, whatever the platform says
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None)
    liquid = dataclasses.replace(COVERSLIP, kind="liquid", thickness_mm=None)
    assert cover_problem(run, _estimate(liquid), on_reference_grid=True) is None
    words = cover_problem(run, _estimate(layer_um=78.0, shift_um=78.0), on_reference_grid=True)
    assert words is not None and "liquid" in words and "Remedy" in words
