"""A scan's points beyond the reference's extent (issue 24's domain run): parts of the surface
this scan sees and the reference did not, which say nothing of the pose and still pulled it.

A steep side's lower part is seen or not as its grazing return clears the threshold, which a
session's level decides: the domain run's cores showed their sides down to 0.75-1.0 mm
below their top where the reference had stopped at 0.33-0.43 mm, 10-12 % of the cloud with no
reference point within 0.15 mm. Registered with them, the lying core's estimate lay 17-20 µm
from its truth (ICP pairs them with the reference's last points of that side, whose
neighbourhood is one-sided); without them 5.6-7.0 µm, the angle alike (0.035-0.058° against
0.052-0.062°). And the match check counted them as points off the reference's surface: a
share of 0.85-0.89, under the verdict's 0.9, on scans of the right sample within 4 µm and
0.05° of its goal (the standing core's, twice in 60).

So where such points are a small part of the cloud (``MIN_SHARE`` to ``MAX_SHARE``) the
estimate is registered again without them and checked on the rest; more than
``MAX_SHARE`` is no longer a side seen further down but another view or another sample,
which the match check must judge on the whole cloud (another sample's share is 0.19-0.60 on
all of it: at most 0.75 on the rest).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from server.estimation.icp import ReferenceModel
from server.geometry.transforms import FloatArray, apply_T, invert_T

__all__ = ["BEYOND_MM", "MAX_SHARE", "MIN_SHARE", "beyond_extent"]

#: A point lies beyond the reference's extent where no reference point lies this close (the
#: match check's ``neighbour_mm``: the distance at which it finds no plane to judge by).
BEYOND_MM = 0.15
#: Fewer than this share of the cloud beyond it: registered as it is (nothing to gain).
MIN_SHARE = 0.02
#: More: the cloud is judged whole (not a side seen further down).
MAX_SHARE = 0.2


def beyond_extent(
    reference: ReferenceModel, points_mm: npt.ArrayLike, *, T_oct_sample: npt.ArrayLike
) -> npt.NDArray[np.bool_] | None:
    """Which of ``points_mm`` (oct frame, now), mapped by the estimate ``T_oct_sample`` onto
    the reference, have no reference point within ``BEYOND_MM``; None where they are under
    ``MIN_SHARE`` or over ``MAX_SHARE`` of the cloud (or the pose is none)."""
    P = np.asarray(points_mm, dtype=np.float64)
    T: FloatArray = np.asarray(T_oct_sample, dtype=np.float64)
    if len(P) == 0 or not np.all(np.isfinite(T)):
        return None
    X = apply_T(reference.T_oct_sample @ invert_T(T), P)
    d, _ = reference.coarse_index.query(X, k=1, distance_upper_bound=BEYOND_MM)
    beyond = ~np.isfinite(np.asarray(d, dtype=np.float64))
    share = float(np.mean(beyond))
    if share < MIN_SHARE or share > MAX_SHARE:
        return None
    return beyond
