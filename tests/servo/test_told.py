"""A hand remedy asks only for what the reference's shape tells (``told``; an outside
tester's case: a sphere put back 7° off was asked twice to be turned 24° and re-seated,
tilted 28°, and ended 89° off)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from kits.near_trial import near_trial, run_near

from server.estimation.free_reading import FreeReading
from server.estimation.observability import FreeDof, Observability
from server.geometry.transforms import make_T
from server.servo.ending import flipped_reach_words
from server.servo.reach import Replacement
from server.servo.told import told_error, told_feature

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

_L_MM = 0.6


def _roll(axis: list[float], point: list[float], k: int) -> FreeDof:
    return FreeDof(
        direction=np.zeros(6),
        ratio=0.001,
        rotation=True,
        axis=np.asarray(axis, dtype=np.float64),
        point_mm=np.asarray(point, dtype=np.float64),
        sample_axis=k,
    )


def _reading(*free: FreeDof, resolved: tuple[bool, ...] | None = None) -> FreeReading:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # turned 90° about z
    obs = Observability(
        ratios=np.linspace(0.001, 1.0, 6),
        length_mm=_L_MM,
        free=free,
        T_reference=make_T(R, np.array([4.0, 4.5, 1.0])),
    )
    n = len(free)
    return FreeReading(
        observability=obs,
        sizes=np.zeros(n),
        widths=np.full(n, 180.0),
        resolved=resolved if resolved is not None else (False,) * n,
    )


def test_a_sphere_is_never_asked_to_turn_only_its_centre_to_shift() -> None:
    centre = np.array([0.0, 0.0, -0.8])  # body frame: below the cap's centroid
    free = _reading(_roll([1, 0, 0], list(centre), 0), _roll([0, 1, 0], list(centre), 1))
    turn_rad = np.deg2rad([-21.1, -18.5, 23.7])
    shift = np.array([-0.4, 0.3, 0.0])
    R = free.observability.T_reference[:3, :3]
    # Turned about its centre (oct frame: R·centre from the origin) and shifted.
    t = shift + np.cross(R @ centre, turn_rad)
    told = told_error(np.concatenate([t, np.rad2deg(turn_rad)]), free)
    np.testing.assert_allclose(told, np.concatenate([shift, np.zeros(3)]), atol=1e-9)
    e = told_feature(np.concatenate([t, turn_rad]), free)
    np.testing.assert_allclose(e, np.concatenate([shift, np.zeros(3)]), atol=1e-9)


def test_a_core_keeps_its_tilt_and_loses_the_turn_about_its_axis() -> None:
    free = _reading(_roll([0, 0, 1], [0, 0, 0], 2))  # standing: its axis along the beam
    told = told_error([0.2, -0.1, 0.0, 6.0, -3.0, 40.0], free)
    np.testing.assert_allclose(told, [0.2, -0.1, 0.0, 6.0, -3.0, 0.0], atol=1e-9)


def test_what_the_fit_tells_and_what_nothing_frees_is_asked_whole() -> None:
    error = [0.2, -0.1, 0.0, 6.0, -3.0, 40.0]
    told = told_error(error, _reading(_roll([0, 0, 1], [0, 0, 0], 2), resolved=(True,)))
    np.testing.assert_allclose(told, error)
    np.testing.assert_allclose(told_error(error, None), error)
    slide = FreeDof(
        direction=np.zeros(6),
        ratio=0.001,
        rotation=False,
        axis=np.array([1.0, 0.0, 0.0]),  # body e1: the oct frame's y here
        point_mm=np.zeros(3),
        sample_axis=0,
    )
    told = told_error(error, _reading(slide))
    np.testing.assert_allclose(told, [0.2, 0.0, 0.0, 6.0, -3.0, 40.0], atol=1e-9)


@pytest.mark.slow
def test_a_sphere_beyond_reach_by_its_untold_turn_gets_no_hand_remedy(tmp_path: Path) -> None:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=60)
    path = tmp_path / "sphere.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    _, result = run_near(near_trial(sample=str(path)))
    reason = result.reason or ""
    assert result.replacement is None, reason
    assert "re-mount" not in reason and "re-seat" not in reason
    assert "does not tell" in reason


def test_a_tilt_beyond_a_quarter_is_a_check_not_a_re_mount() -> None:
    big = Replacement.from_error([0.6, 0.0, 0.0, -152.0, 0.0, 9.0], why="the hexapod's workspace")
    words = flipped_reach_words(big) or ""
    assert "upside down or be another sample" in words
    assert "re-seat" not in words and "hexapod's workspace" not in words  # no "home the robot"
    small = Replacement.from_error([0.6, 0.0, 0.0, -20.0, 0.0, 9.0], why="the hexapod's workspace")
    assert flipped_reach_words(small) is None
    # A slab turned 178° on the en-face view is turned back by hand (the shapes set's).
    turned = Replacement.from_error([0.5, -1.0, 0.0, -5.9, -9.5, -177.7], why="the envelope")
    assert flipped_reach_words(turned) is None


@pytest.mark.slow
def test_another_sample_read_turned_over_is_checked_not_re_seated() -> None:
    _, result = run_near(near_trial(sample="ant", repositioned_sample="fly"))
    reason = result.reason or ""
    assert result.replacement is None, reason
    assert "re-seat" not in reason and "another sample" in reason
