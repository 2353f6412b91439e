"""What an uneven size change leaves undefined (issue 24, point 3): the rigid fit of all the
material turns with the unseen underside by up to ``ANISOTROPY_TURN_DEG_PER_PCT`` per % of
spread between the axes (more on a cut sample), said in the verdict's words; an even change
or none leaves the rotation defined."""

from __future__ import annotations

import numpy as np

from server.estimation.quality import (
    ANISOTROPY_TURN_DEG_PER_PCT,
    PoseQuality,
    change_words,
    rotation_defined_deg,
)


def _quality(
    axes: tuple[float, float, float] | None, *, matched: float, changed: bool = True, **extra
):
    return PoseQuality(
        n_points=1000,
        eigenvalues_mm2=np.ones(3),
        eigen_ratios=np.ones(2),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=1.0,
        icp_rmse_mm=0.005,
        scale_change_pct=None if axes is None else float(np.mean(axes)),
        scale_change_axes_pct=axes,
        matched_reference_fraction=matched,
        changed=changed,
        **extra,
    )


def test_an_uneven_change_on_a_cut_sample_leaves_its_rotation_defined_to_tenths() -> None:
    # The fly cut 20 %, shrunk 3 % and flattened 5 % as its fit read it at the half preset:
    # the whole body's rigid fit turned 0.26° (the estimate ended 0.34° off).
    q = _quality((-2.6, -1.6, -7.6), matched=0.909)
    turn = rotation_defined_deg(q)
    assert abs(turn - ANISOTROPY_TURN_DEG_PER_PCT[1] * 6.0) < 1e-9
    assert turn > 0.34
    words = change_words(q) or ""
    assert "changed unevenly (6.0 % between its axes)" in words and f"±{turn:.2f}°" in words


def test_a_whole_sample_turns_less_and_an_even_change_none() -> None:
    whole = rotation_defined_deg(_quality((-0.1, -3.6, 0.2), matched=1.0))
    assert abs(whole - ANISOTROPY_TURN_DEG_PER_PCT[0] * 3.8) < 1e-9
    assert rotation_defined_deg(_quality((-3.0, -3.0, -3.0), matched=0.8)) == 0.0
    assert rotation_defined_deg(_quality(None, matched=0.8)) == 0.0
    assert rotation_defined_deg(_quality((-2.6, -1.6, -7.6), matched=1.0, changed=False)) == 0.0
    assert "unevenly" not in (change_words(_quality((-3.0, -3.0, -3.0), matched=0.8)) or "")


def test_what_the_view_cannot_tell_is_said_where_the_size_reads_unchanged() -> None:
    # A cut slab that flattened and eroded: the size it tells reads even and small, but the
    # layer lost and the thickness are what it cannot tell, and the verdict says so.
    q = _quality(
        (0.7, 0.7, 0.7),
        matched=0.81,
        scale_held="the view cannot tell the thickness (e3) change: taken as the change of the "
        "axes it tells, nor a surface layer lost or gained from a move along the beam",
    )
    words = change_words(q) or ""
    assert "nor a surface layer lost or gained from a move along the beam" in words
