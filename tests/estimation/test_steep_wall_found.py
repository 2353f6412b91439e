"""What a reference's steep wall, seen at grazing incidence, says of a change (issue 24): an
unchanged standing core whose wall the put-back's scans do not return again is not "changed";
a sample that lost part of its top still is."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.estimation.estimate_quality import change_figures
from server.estimation.icp import ReferenceModel
from server.estimation.icp_pose import refine_pose
from server.geometry.transforms import apply_T, make_T

FloatArray = npt.NDArray[np.float64]
_PITCH_MM = 0.02
_TILT = make_T(Rotation.from_euler("y", 15.0, degrees=True).as_matrix(), [4.0, 4.0, 1.0])


def _top(radius_mm: float = 0.75) -> FloatArray:
    """A standing core's top end seen from above (z down), a low bump off its middle."""
    x, y = np.meshgrid(*(np.arange(-radius_mm, radius_mm, _PITCH_MM),) * 2)
    x, y = x.ravel(), y.ravel()
    keep = x**2 + y**2 < radius_mm**2
    x, y = x[keep], y[keep]
    bump = 0.03 * np.exp(-((x - 0.3) ** 2 + (y - 0.2) ** 2) / 0.05)
    return np.column_stack([x, y, -bump])


def _wall(radius_mm: float = 0.75, depth_mm: float = 0.35) -> FloatArray:
    """The side wall on +x, 120° of it, ``depth_mm`` down from the top's rim."""
    phi, z = np.meshgrid(
        np.arange(-np.pi / 3, np.pi / 3, _PITCH_MM / radius_mm),
        np.arange(_PITCH_MM, depth_mm, _PITCH_MM),
    )
    phi, z = phi.ravel(), z.ravel()
    return np.column_stack([radius_mm * np.cos(phi), radius_mm * np.sin(phi), z])


def _found(reference_points: FloatArray, current_points: FloatArray) -> tuple[float, bool]:
    reference = ReferenceModel(apply_T(_TILT, reference_points))
    T = reference.T_oct_sample
    _, res = refine_pose(reference, apply_T(_TILT, current_points), T_pca=T, T_previous=T)
    assert res.matched_reference_fraction is not None
    figures = change_figures(res)
    assert figures.get("matched_reference_fraction") == res.matched_reference_fraction
    return res.matched_reference_fraction, bool(figures["changed"])


def test_a_grazing_wall_not_seen_again_is_no_change() -> None:
    """Tilted 15°, the core's wall lies 75° from the beam: on the rig's scans of a tilted
    standing core it came back on the reference's scan and on none of the put-back's (22 % of
    the reference "not found again" on an unchanged sample: its verdict said it changed)."""
    top, wall = _top(), _wall()
    assert len(wall) > 0.2 * (len(top) + len(wall))  # a wall that counts, were it counted
    found, changed = _found(np.vstack([top, wall]), top)
    assert found > 0.95, found
    assert not changed


def test_a_top_cut_off_is_still_a_change() -> None:
    """The same reference, the put-back's top missing its +x fifth (cut): still changed."""
    top, wall = _top(), _wall()
    cut = top[top[:, 0] < np.quantile(top[:, 0], 0.8)]
    found, changed = _found(np.vstack([top, wall]), cut)
    assert found < 0.9, found
    assert changed
