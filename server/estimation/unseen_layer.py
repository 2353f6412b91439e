"""An unseen glass's delay taken off the estimate (issue 21): a coverslip seen earlier, checked
by the platform beneath it.

A coverslip or lid tilted beyond ~3.5° off the beam reflects its faces past the fibre: no face
shows, and nothing is corrected for its refraction. A glass plate over the sample delays every
A-scan beneath it by the same amount, (n − 1)·t / cos θ along the beam (its faces are
parallel: the path inside is the same under every A-scan; 78 µm under a 0.15 mm coverslip),
the sample and the platform alike, so the sample's cloud reads rigidly deeper by it. The
platform's shift (``platform_shift``: its offset against the robot's prediction, less the
reference's) reads it too, but only to within ~10 µm (on the soak's rig: 70-71 µm under the
ant's 78 µm; 3-4 µm low with the face seen and corrected): too coarse to take off itself for
a 5 µm tolerance.

So the estimator remembers the glass where its faces showed (``SeenGlass``: its thickness
from the faces' gap n·t, read to about a µm, and its normal in the sample's frame then).
Where a later scan shows no face and the platform lies deeper than at the reference by more
than ``UNSEEN_LAYER_UM``, within ``AGREES_UM`` of the remembered glass's delay at its angle
now (the shift only tells that the glass is still there; the angle hardly matters: 1 / cos θ
is 1.004 at 5°, 1.015 at 10°), that delay is taken off the pose and the cloud along the beam,
and said (``PoseQuality.unseen_layer_um``). Otherwise nothing is taken off and the judge
refuses the scan in words (``judge.unseen_layer``, ``judge.cover_problem``): a layer never
seen (its thickness unknown), a liquid (it delays the sample less than the platform beneath
it, by its own depth in it: no one correction fits the cloud), or a shift the glass does not
explain.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from server.estimation.artefacts import ArtefactReport
from server.estimation.interfaces import N_GLASS
from server.estimation.platform_shift import UNSEEN_LAYER_UM
from server.estimation.quality import PoseQuality
from server.geometry.transforms import FloatArray

__all__ = [
    "AGREES_UM",
    "Moved",
    "SeenGlass",
    "glass_layer_um",
    "seen_glass",
    "without_layer",
]

#: The platform's shift agrees with a remembered glass's delay within this (µm): the shift's
#: error on the soak's rig, 8 µm on the full field and 20 µm high on a window (its centre
#: off the full field's, where the plate's predicted tilt, off by the hand-eye error's
#: ~22 µm per mm, does not cancel against the reference's), and a margin. The delay taken
#: off is the glass's own, not the shift: the shift only says the glass is still there (0
#: without it, hundreds of µm under a liquid).
AGREES_UM = 30.0


@dataclasses.dataclass(frozen=True)
class SeenGlass:
    """A coverslip whose faces showed: what its delay at another angle needs."""

    delay_um: float
    """(n − 1)·t, its delay along its normal (µm)."""
    normal_sample: tuple[float, float, float]
    """Its faces' unit normal in the sample's frame then (it rides on the platform with it)."""


def seen_glass(report: ArtefactReport | None, T_oct_sample: npt.ArrayLike) -> SeenGlass | None:
    """The coverslip ``report`` found and corrected for, with its thickness and normal (None:
    none, or the pose unknown)."""
    R = np.asarray(T_oct_sample, dtype=np.float64)[:3, :3]
    found = () if report is None else report.interfaces
    glass = next((i for i in found if i.kind == "coverslip" and i.corrected), None)
    if glass is None or glass.thickness_mm is None or glass.normal is None:
        return None
    if not np.all(np.isfinite(R)):
        return None
    index = glass.refractive_index or N_GLASS
    n = R.T @ np.asarray(glass.normal, dtype=np.float64)
    delay_um = (index - 1.0) * glass.thickness_mm * 1000.0
    return SeenGlass(delay_um=delay_um, normal_sample=(float(n[0]), float(n[1]), float(n[2])))


def glass_layer_um(
    report: ArtefactReport | None,
    shift_um: float | None,
    glass: SeenGlass | None,
    T_oct_sample: npt.ArrayLike,
) -> float | None:
    """The delay of the remembered ``glass`` at its angle now (the sample at ``T_oct_sample``),
    µm, where no cover's face was corrected nor a glass floor found in ``report`` and the
    platform's ``shift_um`` tells a layer that the glass's delay explains (None: nothing to
    take off)."""
    if glass is None or shift_um is None or shift_um <= UNSEEN_LAYER_UM:
        return None
    found = () if report is None else report.interfaces
    if any(i.corrected or i.kind == "dish" for i in found):
        return None
    R = np.asarray(T_oct_sample, dtype=np.float64)[:3, :3]
    cos_beam = abs(float((R @ np.asarray(glass.normal_sample))[2]))
    if not math.isfinite(cos_beam) or cos_beam < 0.5:
        return None
    delay_um = glass.delay_um / cos_beam
    return delay_um if abs(delay_um - shift_um) <= AGREES_UM else None


class Moved(Protocol):
    """What the delay moves (``estimator.PoseEstimate``'s fields)."""

    @property
    def T_oct_sample(self) -> FloatArray: ...
    @property
    def T_oct_pca(self) -> FloatArray | None: ...
    @property
    def T_fit_ref_cur(self) -> FloatArray | None: ...
    @property
    def points_mm(self) -> FloatArray: ...
    @property
    def quality(self) -> PoseQuality: ...


def without_layer(estimate: Moved, layer_um: float) -> dict[str, Any]:
    """The fields of ``estimate`` (``dataclasses.replace``'s changes) with its pose, PCA frame
    and cloud moved back along the beam (the oct frame's z) by an unseen glass's delay
    ``layer_um`` (a NaN pose stays NaN), and the fit that lays the cloud on the reference
    moved with it."""
    back = np.eye(4)
    back[2, 3] = -layer_um / 1000.0
    P = np.array(estimate.points_mm, dtype=np.float64)
    if len(P):
        P[:, 2] += back[2, 3]
    fit, pca = estimate.T_fit_ref_cur, estimate.T_oct_pca
    return {
        "T_oct_sample": back @ estimate.T_oct_sample,
        "T_oct_pca": None if pca is None else back @ pca,
        "T_fit_ref_cur": None if fit is None else fit @ np.linalg.inv(back),
        "points_mm": P,
        "quality": dataclasses.replace(estimate.quality, unseen_layer_um=layer_um),
    }
