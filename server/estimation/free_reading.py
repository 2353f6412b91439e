"""Reading an estimate's free DoF off the fit (issue 24, point 1): how far it read each DoF the
reference's shape leaves undetermined (``observability``) and how far off it could be and fit as
well, probed on a run's first estimate (``read_free``); their bounds and words
(``FreeReading``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from server.estimation.icp import ReferenceModel
from server.estimation.observability import Observability
from server.geometry.transforms import FloatArray, apply_T, invert_T

__all__ = [
    "RESOLVED_DEG",
    "RESOLVED_MM",
    "UNTOLD_ROLL_DEG",
    "UNTOLD_SLIDE_MM",
    "VALLEY",
    "FreeReading",
    "read_free",
]

#: The offsets (deg for a roll, mm for a slide) at which ``read_free`` probes the fit.
_ROLL_STEPS_DEG = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 180.0)
_SLIDE_STEPS_MM = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
#: Measured on first estimates (``rig``, half preset): the round slab's median distance of
#: the cloud to the reference rose from 1.27 µm at its best to 1.41 at 2° and 1.66 at 4° (its
#: bumps tell the turn: read 0.06-0.21° off the truth); the lying core's and the standing
#: core's wandered by ±5 % over ±8° (their reads 0.9° and 34° off). A free DoF counts as told
#: by its fit (steered by its reading) only where the median rises beyond this factor within
#: ``RESOLVED_*`` of the best on both sides: a clear valley, which the ±5 % wander of a flat
#: profile never makes (the round slab: 1.31x at 4°; the cores: 1.08x at 8°). Elsewhere the
#: DoF is held at the reference's. Either way its width is how far the fit stays within this
#: factor (a flat one's: ≥ 8°; a told one's: ≤ ``RESOLVED_*``, at least the finest step).
VALLEY = 1.2
RESOLVED_DEG = 4.0
RESOLVED_MM = 0.02
#: An untold roll's width: any angle (``FreeReading.words``: "any angle" from 180° up).
UNTOLD_ROLL_DEG = 180.0
#: An untold slide's width: not measured. The probe's fit is point-to-plane: a flat top
#: whose walls the beam does not see fits as well slid anywhere its cloud stays on the top,
#: so its valley is that plateau, cut by the probe's coarse steps (0.5 mm, then 1 mm) and
#: read about a best that is noise on it. The tilted box put back 0.5 mm off (hard cases,
#: full preset) read ±377 µm along e1 with its truth 639 µm off: a FALSE bound. Nothing the
#: cloud tells bounds such a slide (the sample may be larger than the field of view), so no
#: figure is quoted (``FreeReading.words``: "not measured").
UNTOLD_SLIDE_MM = float("inf")


@dataclasses.dataclass(frozen=True)
class FreeReading:
    """An estimate's free DoF: how far it read each from the reference and how far off it
    could be and fit as well."""

    observability: Observability
    sizes: FloatArray
    """The estimate's free parts as the fit reads them (``split``'s units: deg, mm): ICP's
    result moved to the best probed offset."""
    widths: FloatArray
    """How far each could move and fit the reference nearly as well (``VALLEY``); an untold
    roll's ``UNTOLD_ROLL_DEG`` (any angle), an untold slide's ``UNTOLD_SLIDE_MM`` (infinite:
    not measured): the shape does not tell it."""
    resolved: tuple[bool, ...] = ()
    """Per DoF: its width within ``RESOLVED_*``: the estimate keeps the reading (else it is
    held at the reference's)."""

    def bounds(self) -> FloatArray:
        """How far the sample may lie from its reference along each (|read| + width)."""
        return np.abs(self.sizes) + self.widths

    def words(self) -> str:
        """'roll about the sample's long axis (e1) undetermined (± 2.1°): …' per DoF."""
        parts = []
        told = self.resolved or (False,) * len(self.widths)
        for dof, b, w, fit in zip(
            self.observability.free, self.bounds(), self.widths, told, strict=True
        ):
            if dof.rotation:
                size = "any angle" if b >= 180.0 else f"± {b:.2f}°"
            else:  # an untold slide's bound is not measured (``UNTOLD_SLIDE_MM``): no figure
                size = f"± {1000 * b:.0f} µm" if np.isfinite(b) else "not measured"
            if fit:  # steered by its reading, which only the fit's residual tells
                parts.append(
                    f"{dof.words()} weakly determined ({size}): the shape tells it to within "
                    f"{w:g}{'°' if dof.rotation else ' mm'} only, outside the tolerance test"
                )
            else:
                parts.append(f"{dof.words()} undetermined ({size}): the shape does not tell it")
        return "; ".join(parts)


def read_free(
    reference: ReferenceModel,
    obs: Observability,
    points_mm: npt.ArrayLike,
    *,
    T_oct_sample: npt.ArrayLike,
    first: FreeReading | None = None,
) -> tuple[FloatArray, FreeReading]:
    """An estimate's free DoF. On a run's first estimate (``first`` None) each is read off
    the fit itself: the cloud mapped onto the reference with the free part moved by
    ±``_*_STEPS``; told where the median distance rises beyond ``VALLEY`` within
    ``RESOLVED_*`` of its best, else untold (either way its width
    ``VALLEY``'s). Only the first is probed: near the goal the scan samples the surface where
    the reference did, and every DoF then fits best at the reference's (the standing core's
    turn showed a valley 1.4° wide there, 23° from its truth). Later estimates keep ICP's
    reading of a told DoF and are **held** at the reference's along an untold one, so the
    loop never steers by what the shape does not tell (the standing core steered by its read,
    34° off its truth, ended 39° off); the bound of an untold one is then the first read's
    size plus its width, since nothing moved it. ~25 ms on the first estimate."""
    T = np.asarray(T_oct_sample, dtype=np.float64)
    sizes = obs.sizes(T)
    if first is None:
        first = _probe(reference, obs, points_mm, T=T, sizes=sizes)
        sizes = first.sizes
    told = np.array(first.resolved, dtype=bool)
    shown = np.where(told, sizes, first.sizes)
    reading = FreeReading(
        observability=obs, sizes=shown, widths=first.widths, resolved=first.resolved
    )
    return obs.held(T, np.where(told, sizes, 0.0)), reading


def _probe(
    reference: ReferenceModel,
    obs: Observability,
    points_mm: npt.ArrayLike,
    *,
    T: FloatArray,
    sizes: FloatArray,
) -> FreeReading:
    """``read_free``'s probe of the fit along each free DoF (the first estimate's)."""
    T_ref = reference.T_oct_sample
    P = np.asarray(points_mm, dtype=np.float64)
    P = P[:: max(1, len(P) // 3000)]
    sizes = sizes.copy()
    widths = np.zeros(len(sizes))
    resolved = []
    for k, dof in enumerate(obs.free):
        steps = _ROLL_STEPS_DEG if dof.rotation else _SLIDE_STEPS_MM
        offsets = np.array([0.0, *steps, *(-s for s in steps)])
        fits = []
        for off in offsets:
            probe = sizes.copy()
            probe[k] += off
            T_probe = obs.held(T, probe)
            fits.append(reference.start_residual_mm(apply_T(T_ref @ invert_T(T_probe), P)))
        fit = np.array(fits)
        best = float(offsets[int(np.argmin(fit))])
        valley = float(np.max(np.abs(offsets[fit <= VALLEY * fit.min()] - best)))
        told = valley <= (RESOLVED_DEG if dof.rotation else RESOLVED_MM)
        # The bound's width is the valley's, never under the probe's finest step: ICP's
        # reading near the goal lies anywhere in it (the width within 5 % of the best,
        # 0-0.5°, was broken by 0.3-2.4° in the domain run: the round slab's turn, the lying
        # core's roll). An untold roll's is any angle: a valley wider than ``RESOLVED_DEG``
        # is the first view's difference from the reference's, not the shape telling it
        # (the turned domain run's standing core 40: a valley of ±16°, its truth 28° off);
        # an untold slide's is not measured (``UNTOLD_SLIDE_MM``: a plateau, not a valley).
        untold = UNTOLD_ROLL_DEG if dof.rotation else UNTOLD_SLIDE_MM
        widths[k] = max(valley, steps[0]) if told else untold
        if not told:
            sizes[k] += best  # the fit's best read; a told one keeps ICP's
        resolved.append(bool(told))
    return FreeReading(observability=obs, sizes=sizes, widths=widths, resolved=tuple(resolved))
