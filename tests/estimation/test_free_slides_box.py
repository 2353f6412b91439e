"""A flat top with vertical walls (hard cases' tilted box, 3 x 2 x 0.5 mm): a top-down scan
sees no sideways normals, so both in-plane slides and the turn about the beam are free. On
the code before, the full preset named both slides "e1" (their eigenvectors' slide parts
lay anywhere in the plane), and the probe's point-to-plane plateau quoted "e1 undetermined
(±377 µm)" with the truth 639 µm off: a FALSE bound. An untold slide now quotes none."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from server.bench.demo import run_trial, trial_rig
from server.bench.trials import Trial
from server.estimation.free_reading import (
    _SLIDE_STEPS_MM,
    UNTOLD_SLIDE_MM,
    _probe,
)
from server.estimation.observability import FreeDof, Observability
from server.geometry.transforms import make_T, pose_error

REFERENCE_POSE = [4.0, 4.5, 1.0, 6.0, 4.0, 5.0]
PUT_BACK = [4.4, 4.2, 1.1, 8.0, 3.0, 12.0]


def _box_trial(tmp_path: Path) -> Trial:
    box = trimesh.creation.box(extents=(3.0, 2.0, 0.5))
    box.apply_translation(-box.bounds[0])  # as the tester's mesh: a corner at the origin
    path = tmp_path / "box.ply"
    box.export(path)
    return Trial(
        test=1,
        sample=str(path),
        reference_pose=REFERENCE_POSE,
        initial_pose=PUT_BACK,
        lambda_t=3,
        lambda_r=0.52,
    )


def test_a_boxs_free_slides_are_told_apart_one_name_each(tmp_path: Path) -> None:
    setup = trial_rig(_box_trial(tmp_path), method="pca+icp", preset="full", realism="rig")
    obs = setup.reference.estimator.observability()
    assert obs is not None
    slides = [dof for dof in obs.free if not dof.rotation]
    rolls = [dof for dof in obs.free if dof.rotation]
    assert len(slides) == 2 and len(rolls) == 1 and rolls[0].sample_axis == 2
    assert {dof.sample_axis for dof in slides} == {0, 1}, [d.words() for d in slides]
    A = np.stack([dof.axis for dof in slides])
    np.testing.assert_allclose(A @ A.T, np.eye(2), atol=1e-9)  # an orthonormal pair
    words = [dof.words() for dof in obs.free]
    assert len(set(words)) == len(words)


class _Plateau:
    """A stand-in reference: the fit of a flat top's cloud slid by ``offset`` mm stays as
    good while the cloud stays on the top (to ±0.7 mm), then its points fall off."""

    T_oct_sample = np.eye(4)

    def __init__(self) -> None:
        self._offsets = iter([0.0, *_SLIDE_STEPS_MM, *(-s for s in _SLIDE_STEPS_MM)])

    def start_residual_mm(self, X: np.ndarray) -> float:
        return 1e-3 * (1.0 + 20.0 * (abs(next(self._offsets)) > 0.7))


def test_an_untold_slides_bound_is_not_quoted() -> None:
    """The plateau's edge lies between the probe's steps (0.5, 1 mm): on the code before its
    width read 0.5 mm, and a truth 0.65 mm off, fitting as well, broke the bound."""
    dof = FreeDof(
        direction=np.r_[1.0, 0, 0, 0, 0, 0],
        ratio=1e-5,
        rotation=False,
        axis=np.array([1.0, 0.0, 0.0]),
        point_mm=np.zeros(3),
        sample_axis=0,
    )
    obs = Observability(ratios=np.linspace(1e-5, 1, 6), length_mm=1.0, free=(dof,))
    reading = _probe(_Plateau(), obs, np.zeros((10, 3)), T=np.eye(4), sizes=np.zeros(1))  # type: ignore[arg-type]
    assert reading.resolved == (False,)
    assert reading.widths[0] == UNTOLD_SLIDE_MM and reading.bounds()[0] >= 0.65
    words = reading.words()
    assert "not measured" in words and "µm" not in words, words


def _slide(axis: int) -> FreeDof:
    e = np.eye(3)[axis]
    return FreeDof(
        direction=np.r_[e, 0.0, 0, 0], ratio=1e-5, rotation=False, axis=e,
        point_mm=np.zeros(3), sample_axis=axis,
    )  # fmt: skip


def test_a_turn_about_any_upright_line_is_all_free_with_both_slides() -> None:
    """A flat top's turn about the beam is free about any upright line (with both slides
    free): the axis line the shape gives (here 1 mm off the centroid) is one of many. Held
    slides first, its lever arm stayed in the "determined" error (the tilted box: 83-137 µm
    judged off after a converged); rolls first, the slides take it."""
    roll = FreeDof(
        direction=np.r_[0.0, 0, 0, 0, 0, 1],
        ratio=2e-5,
        rotation=True,
        axis=np.array([0.0, 0.0, 1.0]),
        point_mm=np.array([1.0, 0.0, 0.0]),
        sample_axis=2,
    )
    obs = Observability(
        ratios=np.linspace(1e-5, 1, 6), length_mm=1.0, free=(_slide(0), _slide(1), roll)
    )
    turn = FreeDof.motion(dataclasses.replace(roll, point_mm=np.array([0.3, -0.5, 0.0])), 7.0)
    T = turn @ make_T(np.eye(3), np.array([0.2, 0.1, 0.0]))
    determined, sizes = obs.split(pose_error(np.eye(4), T))
    np.testing.assert_allclose(determined, np.zeros(6), atol=1e-9)
    assert sizes[2] == pytest.approx(7.0)  # the turn, whichever line it was about


@pytest.mark.slow
def test_the_put_back_box_quotes_no_false_bound(tmp_path: Path) -> None:
    """The tester's case end to end (full preset, ``rig``, fast): every bound quoted holds,
    and no slide is quoted a figure (~2 min)."""
    result = run_trial(
        _box_trial(tmp_path), preset="full", realism="rig", strategy="fast"
    ).to_json()
    rows = result["undetermined"]
    assert rows and all(row["holds"] for row in rows), rows
    assert "µm): the shape does not tell it" not in result["reason"], result["reason"]
    assert not result["false_converged"]  # on the code before: 83-137 µm "determined" off
    names = [row["dof"] for row in rows]
    assert len(set(names)) == len(names)
