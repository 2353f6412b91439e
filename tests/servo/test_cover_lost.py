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
from server.servo.judge import cover_problem, layer_unread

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
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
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
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
    assert cover_problem(run, _estimate(DISH), on_reference_grid=True) is None
    assert run.cover is None
    assert cover_problem(run, _estimate(), on_reference_grid=True) is None


def test_a_platform_deeper_than_at_the_reference_with_no_cover_seen_is_a_scan_not_used() -> None:
    """An unseen cover (issue 21): the platform reads as much deeper as the sample beneath the
    layer (+70-75 µm under a coverslip tilted 5°, −30 to +26 µm without a cover: the
    artefacts set and a soak at ``rig``); a dish seen in the run explains it (the platform
    seen through its glass)."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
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
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
    assert cover_problem(run, _estimate(DISH), on_reference_grid=False) is None
    assert run.floor == DISH
    assert cover_problem(run, _estimate(shift_um=89.0), on_reference_grid=True) is None


def test_a_lost_coverslip_whose_delay_the_platform_measures_is_used_if_the_two_agree() -> None:
    """A coverslip seen earlier in the run (150 µm of glass) and lost as the robot turned
    the sample: the estimator took the platform's shift off as an unseen glass's delay. The
    glass seen earlier predicts (n − 1)·t / cos θ, 78 µm near the beam: a shift that agrees
    is that glass, one that does not is refused in words (another layer, or a misread)."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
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
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
    liquid = dataclasses.replace(COVERSLIP, kind="liquid", thickness_mm=None)
    assert cover_problem(run, _estimate(liquid), on_reference_grid=True) is None
    words = cover_problem(run, _estimate(layer_um=78.0, shift_um=78.0), on_reference_grid=True)
    assert words is not None and "liquid" in words and "Remedy" in words


def test_a_scan_reading_no_platform_after_an_unseen_glass_was_taken_off_is_not_used() -> None:
    """Soak seed 5, test 14: the branch under a coverslip tilted past the scanner (no face
    seen in the run); its coarse and full scans read the platform and took the glass's 78 µm
    off (``estimation.unseen_layer``), its windows read no platform and took nothing off: the
    job servoed to them and failed 39-77 µm off, its words blaming the estimate's noise. Such
    a window is refused in the glass's words (and the loop takes no window again:
    ``judge.layer_unread``)."""
    run = SimpleNamespace(cover=None, floor=None, cover_R_oct_sample=None, layer_um=None)
    window = _estimate()  # no face, no platform read, nothing taken off
    # no glass taken off yet in the run: nothing to miss
    assert cover_problem(run, window, on_reference_grid=True) is None
    assert not layer_unread(run, window)  # type: ignore[arg-type]
    coarse = _estimate(shift_um=85.5, layer_um=78.3)
    assert cover_problem(run, coarse, on_reference_grid=False) is None  # used, remembered
    assert run.layer_um == 78.3
    assert layer_unread(run, window)  # type: ignore[arg-type]
    # a scan that sees the cover's faces is corrected for them: nothing unread
    assert not layer_unread(run, _estimate(COVERSLIP))  # type: ignore[arg-type]
    words = cover_problem(run, window, on_reference_grid=True)
    assert words is not None and "78 µm" in words and "coverslip" in words
    assert "reads no platform" in words and "Remedy" in words and "2-3°" in words
    # a scan that read the platform and took the glass off again is used
    assert (
        cover_problem(run, _estimate(shift_um=86.0, layer_um=78.4), on_reference_grid=True) is None
    )
    # one that read the platform and found no layer is judged as before (``unseen_layer``)
    assert cover_problem(run, _estimate(shift_um=3.0), on_reference_grid=True) is None
    # a window off the reference's grid is not judged by it
    assert cover_problem(run, window, on_reference_grid=False) is None


def test_a_window_cut_for_good_is_never_taken_again() -> None:
    """``Windows.cut(for_good=True)``: the run takes no window again, whatever the cloud."""
    from server.devices.presets import get_preset
    from server.servo.fast_params import FastParams
    from server.servo.fast_windows import Windows

    grid = get_preset("half")
    windows = Windows(reference_pattern=grid, params=FastParams(), enabled=True)
    cloud = np.array([[3.0, 3.0, 1.0], [4.0, 4.0, 1.0]])
    windows.see(cloud)
    assert windows.next is not None
    windows.cut()
    windows.see(cloud)
    assert windows.enabled and windows.next is not None  # one cut: the next cloud places one
    windows.cut(for_good=True)
    windows.see(cloud)
    assert not windows.enabled and windows.next is None
