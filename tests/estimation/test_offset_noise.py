"""A surface offset read within its own noise is no change claimed (issue 24): the
similarity fit's offset carries its standard error, and the ``changed`` flag and the
verdict's words ask for an offset beyond it."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.estimation.estimate_quality import change_figures
from server.estimation.icp import IcpResult
from server.estimation.quality import PoseQuality, change_words


def _result(offset_um: float, std_um: float | None) -> IcpResult:
    return IcpResult(
        T_ref_cur=np.eye(4),
        fitness=1.0,
        inlier_rmse_mm=0.002,
        init="previous",
        surface_offset_um=offset_um,
        surface_offset_std_um=std_um,
        matched_reference_fraction=1.0,
        scale_change_pct=0.0,
    )


def test_an_offset_within_its_noise_is_no_change() -> None:
    """A standing core read 5.8 µm ± 3.0 on an unchanged put-back: its verdict said "its
    surface lies 6 µm beneath the reference's" and "the sample changed since its reference"."""
    figures = change_figures(_result(5.8, 3.0))
    assert not figures["changed"]
    q = PoseQuality(
        n_points=1000,
        eigenvalues_mm2=np.ones(3),
        eigen_ratios=np.ones(2),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.002,
        **figures,
    )
    q = dataclasses.replace(q, changed=True)  # flagged for another reason: no offset words
    words = change_words(q)
    assert words is not None and "beneath" not in words


def test_an_offset_beyond_its_noise_is_a_change() -> None:
    """The fly eroded 10 µm read 17.7 µm ± 1.5: still changed, and said."""
    figures = change_figures(_result(17.7, 1.5))
    assert figures["changed"]
    assert change_figures(_result(6.0, None))["changed"]  # no error known: the old rule


def test_the_steps_damping_keeps_the_offset_rule_the_words_dropped() -> None:
    """The fast plan damps its steps where the fit moves the pose by change terms
    (``fits_change``), significant or not: an offset of 5.8 µm ± 3.0 is no change claimed but
    still damps, as every job's steps did before the words' rule changed (the backup-restore
    and two-rig jobs' trajectories hung on it); one within 5 µm does neither."""
    noisy = change_figures(_result(5.8, 3.0))
    assert not noisy["changed"] and noisy["fits_change"]
    eroded = change_figures(_result(17.7, 1.5))
    assert eroded["changed"] and eroded["fits_change"]
    small = change_figures(_result(3.0, 0.5))
    assert not small["changed"] and not small["fits_change"]
