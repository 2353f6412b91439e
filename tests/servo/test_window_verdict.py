"""issue 27: the verdict's last scan may be a window instead of the full scan (2.37 s at the
full preset), but only where the window carries the full field's evidence
(``servo.whole_view``): the whole sample as the reference saw it inside it, the run's last
full-field look showing no material beyond it and the sample not moved on its mount, the
platform's plate read. Each refusal below is a case where the full scan was needed."""

from __future__ import annotations

import dataclasses
import types
from typing import Any

import numpy as np
import pytest
from kits.put_back import fly_put_back

import server.servo.command as command
from server.geometry.transforms import make_T, pose_error, pose_to_T
from server.servo.strategy import FastParams
from server.servo.whole_view import FieldLook, window_problem

TOL = (0.005, 0.05)  # the fast strategy's tolerances (mm, deg)


def _run(monkeypatch: pytest.MonkeyPatch, **fast: Any) -> tuple[Any, Any, list[dict[str, Any]]]:
    """Trial 6 (the fly, 18° about z) at the half preset: the result, its true error and the
    arguments of every window's check."""
    calls: list[dict[str, Any]] = []
    checked = command.window_problem

    def spy(estimate: Any, **kw: Any) -> str | None:
        calls.append({"estimate": estimate, **kw})
        return checked(estimate, **kw)

    monkeypatch.setattr(command, "window_problem", spy)
    put_back = fly_put_back(preset="half")
    result = put_back.loop(strategy="fast", acquire_followup=False, fast=FastParams(**fast)).run()
    T_ref = pose_to_T(put_back.trial.reference())
    true = pose_error(T_ref, put_back.rig.true_T_oct_sample())
    return result, true, calls


@pytest.fixture(scope="module")
def windowed() -> tuple[Any, Any, list[dict[str, Any]]]:
    with pytest.MonkeyPatch.context() as mp:
        return _run(mp)


def test_the_verdict_ends_on_a_window_that_carries_the_full_scans_evidence(windowed) -> None:
    result, true, calls = windowed
    assert result.state == "converged", result.reason
    assert np.linalg.norm(true[:3]) < 3 * TOL[0] and np.linalg.norm(true[3:]) < 3 * TOL[1]
    patterns = [r.pattern for r in result.records]
    assert patterns[-1].startswith("half@"), patterns  # a window of the reference's grid
    assert "half" not in patterns, patterns  # no full scan at all
    assert "whole sample inside" in result.reason
    assert calls and window_problem(**calls[-1]) is None


def test_without_the_window_verdict_the_same_run_ends_on_a_full_scan_later(
    monkeypatch: pytest.MonkeyPatch, windowed
) -> None:
    result = windowed[0]
    plain, _, _ = _run(monkeypatch, window_verdict=False)
    assert plain.state == "converged", plain.reason
    assert plain.records[-1].pattern == "half"
    # The full scan costs 4x a window's A-scans at least (region_max_share 0.5 and more).
    assert result.rig_time_s < plain.rig_time_s


def _last(windowed) -> dict[str, Any]:
    calls = windowed[2]
    return dict(calls[-1])


def test_material_beyond_the_window_in_the_full_field_look_refuses_it(windowed) -> None:
    args = _last(windowed)
    field: FieldLook = args["field"]
    window = args["window"]
    # A fleck 0.3 mm beyond the window's +x border, carried with the sample.
    T = args["estimate"].T_oct_sample
    x_hi = window.origin_mm[0] + window.fov_mm[0] + 0.3
    fleck_oct = np.array([[x_hi, window.origin_mm[1] + 0.5 * window.fov_mm[1], T[2, 3]]])
    fleck = (np.linalg.inv(T) @ np.append(fleck_oct[0], 1.0))[:3]
    seen = dataclasses.replace(field, cloud_sample_mm=np.vstack([field.cloud_sample_mm, fleck]))
    words = window_problem(**{**args, "field": seen})
    assert words is not None and "beyond the window" in words
    # Other material in view that lowers the look's match share, or a look at the border.
    low = dataclasses.replace(field, share=0.8)
    assert window_problem(**{**args, "field": low}) is not None
    assert window_problem(**{**args, "field": dataclasses.replace(field, touches_border=True)})
    assert window_problem(**{**args, "field": None}) is not None  # no full-field look at all


@pytest.mark.parametrize(
    "shift", [(0.1, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)], ids=["slid 0.1 mm", "turned 1 deg"]
)
def test_a_sample_moved_on_its_mount_since_the_full_field_look_refuses_it(windowed, shift) -> None:
    args = _last(windowed)
    field: FieldLook = args["field"]
    assert field.T_platform_sample is not None
    dx, dy, dz, turn_deg = shift
    c, s = np.cos(np.deg2rad(turn_deg)), np.sin(np.deg2rad(turn_deg))
    slip = make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [dx, dy, dz])
    moved = dataclasses.replace(field, T_platform_sample=field.T_platform_sample @ slip)
    words = window_problem(**{**args, "field": moved})
    assert words is not None and "moved on its mount" in words


def test_a_reference_reaching_beyond_the_window_or_a_cut_cloud_refuses_it(windowed) -> None:
    args = _last(windowed)
    ref, window = args["reference"], args["window"]
    # The reference had a part 0.3 mm beyond where the window ends (a leg the scan lost).
    T_ref = ref.T_oct_sample
    T_cur = args["estimate"].T_oct_sample
    x_hi = window.origin_mm[0] + window.fov_mm[0] + 0.3
    at_cur = np.array([x_hi, window.origin_mm[1] + 0.5 * window.fov_mm[1], T_cur[2, 3], 1.0])
    leg = (T_ref @ np.linalg.inv(T_cur) @ at_cur)[:3]
    longer = types.SimpleNamespace(
        points_mm=np.vstack([ref.points_mm, leg]),
        T_oct_sample=T_ref,
        platform_offset_um=ref.platform_offset_um,
    )
    words = window_problem(**{**args, "reference": longer})
    assert words is not None and "reference's sample" in words
    # A window 0.35 mm narrower on each side than the one taken: the clouds reach its margin.
    narrow = type(window).over(
        name="narrow",
        origin_mm=(window.origin_mm[0] + 0.35, window.origin_mm[1] + 0.35),
        size_mm=(window.fov_mm[0] - 0.7, window.fov_mm[1] - 0.7),
        ascans=(10, 10),
        like=window,
    )
    assert window_problem(**{**args, "window": narrow}) is not None


def test_a_window_that_did_not_read_the_platform_refuses_it(windowed) -> None:
    """The unseen-layer check (``judge.unseen_layer``) needs the plate's depth: a window
    without it is not the full scan's evidence."""
    args = _last(windowed)
    est = args["estimate"]
    assert args["reference"].platform_offset_um is not None
    blind = dataclasses.replace(
        est, quality=dataclasses.replace(est.quality, platform_shift_um=None)
    )
    words = window_problem(**{**args, "estimate": blind})
    assert words is not None and "plate" in words


def test_the_loop_takes_the_full_scan_where_the_field_look_saw_material_beyond(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The loop's wiring: with every full-field look seeing a fleck far beyond any window, no
    window ends the series: the verdict's last scan is the full pattern, as before."""
    looked = command.field_look

    def with_fleck(estimate: Any, **kw: Any) -> FieldLook:
        look = looked(estimate, **kw)
        far = look.cloud_sample_mm.mean(axis=0) + np.array([2.5, 0.0, 0.0])
        return dataclasses.replace(look, cloud_sample_mm=np.vstack([look.cloud_sample_mm, far]))

    monkeypatch.setattr(command, "field_look", with_fleck)
    result, true, calls = _run(monkeypatch)
    assert result.state == "converged", result.reason
    assert result.records[-1].pattern == "half"
    assert calls and all(window_problem(**c) is not None for c in calls)
    assert np.linalg.norm(true[:3]) < 3 * TOL[0] and np.linalg.norm(true[3:]) < 3 * TOL[1]
