"""Which sizes the view tells, for the anisotropic fit (``icp_aniso``): from the first
iteration's unweighted normal equations, the scale parameters fitted (a told axis its own, a
held one following told ones, a shear between two told axes where it is told), whether the
surface offset is fitted beside them, and each axis's sensitivity (its Schur complement)."""

from __future__ import annotations

import numpy as np

from server.estimation.scale_fit import ScaleFitParams, Sensitivity, schur
from server.geometry.transforms import FloatArray

PAIRS = ((0, 1), (0, 2), (1, 2))
"""The shears' axis pairs, in their order among the parameters."""
#: The strain's columns in ``icp_aniso._jacobian``: the three axes' scales, then the shears.
STRAIN = [6, 7, 8, 10, 11, 12]


def choose_scales(
    A: FloatArray, count: int, p: ScaleFitParams
) -> tuple[FloatArray | None, bool, tuple[bool, bool, bool], FloatArray]:
    """The scale parameters (a (k, 6) mix of the strain's increments, 3 axes and 3 shears: a
    told axis its own, a held one follows told ones, ``held_sources``), whether the offset is
    fitted, which axes are told, and each axis's sensitivity, from the unweighted 13x13
    normal equations of ``count`` points."""
    iso = np.zeros(3)
    # The similarity fit's rule for the isotropic scale and the offset beside it.
    T8 = np.zeros((13, 8))
    T8[:6, :6] = np.eye(6)
    T8[6:9, 6] = 1.0
    T8[9, 7] = 1.0
    s = Sensitivity.of(T8.T @ A @ T8, count)
    if not s.scale_observable(p):
        return None, False, (False, False, False), iso
    use_offset = p.fit_offset and (
        s.scale_beside_offset_mm >= p.min_scale_beside_offset_mm
        and s.offset >= p.min_offset_sensitivity
    )
    others = [*range(6), *([9] if use_offset else [])]
    sens = np.array(
        [schur(A, 6 + k, [*others, *(6 + i for i in range(3) if i != k)], count) for k in range(3)]
    )
    told = tuple(bool(v >= p.min_axis_sensitivity_mm) for v in sens)
    fitted = [k for k in range(3) if told[k]]
    if not p.anisotropic or not fitted:
        return np.array([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]]), use_offset, (False,) * 3, sens
    rows = {k: np.zeros(6) for k in fitted}
    for k in fitted:
        rows[k][k] = 1.0
    for h in (k for k in range(3) if not told[k]):
        for f in (sources := held_sources(h, told)):
            rows[f][h] = 1.0 / len(sources)
    strain = list(rows.values())
    diagonal = [*others, 6, 7, 8]
    for k, (a, b) in enumerate(PAIRS):  # a shear between two told axes, where it is told
        if (
            p.fit_shear
            and told[a]
            and told[b]
            and schur(A, 10 + k, diagonal, count) >= p.min_axis_sensitivity_mm
        ):
            row = np.zeros(6)
            row[3 + k] = 1.0
            strain.append(row)
    mix = np.array(strain)
    if use_offset:  # and where the offset is still told beside the strain so fitted
        T = np.zeros((13, 7 + len(mix)))
        T[:6, :6] = np.eye(6)
        T[STRAIN, 6 : 6 + len(mix)] = mix.T
        T[9, -1] = 1.0
        B = T.T @ A @ T
        k = B.shape[0] - 1
        use_offset = schur(B, k, list(range(k)), count) >= p.min_offset_sensitivity
    return mix, use_offset, (told[0], told[1], told[2]), sens


def held_sources(held: int, told: tuple[bool, ...]) -> list[int]:
    """The told axes a held one follows: a lateral axis the other lateral one (a shrinkage
    is isotropic, a flattening along the beam alone), the thickness the told lateral ones,
    else every told axis."""
    if held < 2 and told[1 - held]:
        return [1 - held]
    lateral = [k for k in (0, 1) if told[k]]
    if held == 2 and lateral:
        return lateral
    return [k for k in range(3) if told[k]]
