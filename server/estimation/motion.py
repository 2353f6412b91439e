"""The sample's axial motion while the C-scan is taken (issue 21, point 2): B-scan to B-scan
consistency of the surface.

A C-scan is ny B-scans (y, the slow axis) of nx A-scans (x, the fast one), 2.4 s at the full
preset: a table's vibration, the hexapod settling after a move or a slow creep moves the whole
view along the beam between B-scans, by the same amount for every A-scan of one B-scan (5 ms).
Between consecutive B-scans each A-scan's depth changes by the surface's slope times the
pitch plus that motion; the median over the B-scan's A-scans (those whose depth changed by
under ``STEP_MAX_MM``: the steep parts and edges left out) is dominated by the platform and the
sample's gentle parts. Summed, these steps give each B-scan's depth profile; its smooth part
(a polynomial of degree ``DEGREE`` over the B-scans: the view's shape and tilt, and any motion
slower than that, which no single volume can tell from a tilt) is taken off, and what is left
is the motion. It is corrected per B-scan (each B-scan's depths moved back by it) when its rms
exceeds ``MIN_RMS_UM`` (clean volumes read 0.05-0.3 µm), and answered with a rescan
beyond ``RESCAN_RMS_UM`` or a jump beyond ``RESCAN_JUMP_UM`` (a knock: a B-scan's A-scans move
too, and laterally, which no axial shift undoes).

~0.5 ms on a full volume's (400, 450) depth map (128 A-scans of each B-scan).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.artefacts import ScanMotion
from server.estimation.fast import steps as steps_fast
from server.estimation.implementation import segmentation_is_fast
from server.estimation.surface import SurfaceMap
from server.geometry.transforms import FloatArray

__all__ = ["DEGREE", "MIN_RMS_UM", "RESCAN_JUMP_UM", "RESCAN_RMS_UM", "corrected", "measure"]

#: The depth profile's smooth part: a polynomial of this degree over the B-scans.
DEGREE = 5
#: Steps between B-scans larger than this are an edge or a steep face, not counted (a knock
#: moves the whole B-scan by more, and the median of the rest still reads it).
STEP_MAX_MM = 0.1
#: … and, for the roughness of a correction, second differences larger than this (a knock's
#: are twice its jump).
_ROUGH_MAX_MM = 0.1
#: The steps' second median takes the A-scans within this of the first.
_REFINE_MM = 0.003
#: B-scan pairs need this share of their A-scans valid in both: the view's broad part (the
#: platform, a large sample), whose step the median reads; a sample's narrow patch alone (the
#: fly under water, its platform beyond the range) is all shape, changing from B-scan to
#: B-scan faster than the polynomial follows, and was read as 0.9 µm rms of motion.
_MIN_PAIR_SHARE = 0.25
#: A-scans per B-scan the steps are read from.
_ROWS = 128
#: A correction is taken only where it smooths the surface by this share (``_smoother``):
#: 1 µm rms of the simulator's vibration smooths it by 15-20 %, a shape read as motion roughens it.
_MIN_GAIN = 0.1
#: Motion is corrected from this rms up (µm)
MIN_RMS_UM = 0.5
#: and answered with a rescan beyond this rms (µm)
RESCAN_RMS_UM = 15.0
#: or this jump between two B-scans (µm).
RESCAN_JUMP_UM = 25.0


def offsets_um(surface: SurfaceMap) -> npt.NDArray[np.float64] | None:
    """(ny,) each B-scan's axial offset beyond the view's smooth shape (µm, deeper > 0);
    None: too few B-scans with a surface."""
    # Every k-th A-scan of each B-scan, ~128: the median's noise ~0.2 µm, a fifth of the
    # time of all 400 (2 ms on a full volume).
    step = max(1, surface.shape[0] // _ROWS)
    nx, ny = len(range(0, surface.shape[0], step)), surface.shape[1]
    if ny < 3 * (DEGREE + 1):
        return None
    steps: npt.NDArray[np.floating[Any]]
    counts: npt.NDArray[np.integer[Any]]
    if segmentation_is_fast():  # one pass per pair of B-scans (``fast.steps``): the same steps
        steps, counts = steps_fast.bscan_steps(
            surface.depth_mm,
            surface.k_index,
            step=step,
            max_step_mm=STEP_MAX_MM,
            refine_mm=_REFINE_MM,
        )
    else:
        steps, counts = _steps(surface, step)
    good = counts >= max(8, _MIN_PAIR_SHARE * nx)
    if good.sum() < 3 * (DEGREE + 1):
        return None
    # A pair without enough A-scans takes its neighbours' step (interpolated): a zero there
    # was a kink in the profile wherever the view is tilted (a coarse scan of a platform
    # tilted by 3°: 5 µm per B-scan, read as 20 µm jumps).
    idx = np.arange(ny - 1)
    filled = np.interp(idx, idx[good], steps[good].astype(np.float64))
    profile = np.concatenate([[0.0], np.cumsum(filled)])
    # The B-scans the measured steps reach: beyond the first and last, nothing is known.
    first, last = int(idx[good][0]), int(idx[good][-1]) + 1
    has = np.zeros(ny, np.bool_)
    has[first : last + 1] = True
    j = np.arange(ny, dtype=np.float64)
    t = (j - j.mean()) / max(j.std(), 1.0)
    coef = np.polynomial.polynomial.polyfit(t[has], profile[has], DEGREE)
    residual = profile - np.polynomial.polynomial.polyval(t, coef)
    residual[~has] = 0.0
    return 1000.0 * residual


def _steps(
    surface: SurfaceMap, step: int
) -> tuple[npt.NDArray[np.floating[Any]], npt.NDArray[np.integer[Any]]]:
    """(ny - 1,) each pair of B-scans' median depth step over every ``step``-th A-scan, and
    how many A-scans it is the median of (numpy: ``fast.steps``' oracle)."""
    # float32: 0.1 nm at these depths, and half the partitions' memory (0.55 -> 0.4 ms).
    depth = surface.depth_mm[::step].astype(np.float32)
    valid = surface.k_index[::step] >= 0
    d = depth[:, 1:] - depth[:, :-1]
    ok = valid[:, 1:] & valid[:, :-1] & (np.abs(d) < STEP_MAX_MM)
    steps = _column_medians(d, ok)
    # Again, of the A-scans near that first median only: the view's flat majority, not the
    # sample's slopes (they moved the median by a fraction of a µm from pair to pair).
    near = ok & (np.abs(d - steps[None, :]) < _REFINE_MM)
    return _column_medians(d, near), near.sum(axis=0)


def measure(surface: SurfaceMap) -> tuple[ScanMotion | None, npt.NDArray[np.float64] | None]:
    """The motion seen in ``surface`` and the per-B-scan offsets to take off (None: none to
    correct)."""
    off = offsets_um(surface)
    if off is None:
        return None, None
    rms = float(np.sqrt(np.mean(off**2)))
    jump = float(np.max(np.abs(np.diff(off)))) if len(off) > 1 else 0.0
    # Either only where taking the offsets off smooths the surface: offsets that came of the
    # view's shape (the branch's bent cylinder filling a coarse scan: 7.9 µm rms, 38 µm
    # jumps read on a still sample) do not.
    big = rms > RESCAN_RMS_UM or jump > RESCAN_JUMP_UM
    if big:  # a rescan costs a scan: asked for only where the offsets clearly are motion
        return ScanMotion(rms, jump, corrected=False, rescan=_smoother(surface, off, 0.5)), None
    correct = rms >= MIN_RMS_UM and _smoother(surface, off, _MIN_GAIN)
    motion = ScanMotion(rms_um=rms, max_jump_um=jump, corrected=correct, rescan=False)
    return motion, (off if correct else None)


def _column_medians(d: npt.NDArray[np.floating], ok: npt.NDArray[np.bool_]) -> FloatArray:
    """Each column's median of ``d`` where ``ok`` (rows x columns): every missing value
    replaced by +big or -big, as many of each, which leaves the median of the rest in place;
    np.partition of the transposed rows (np.median took 5x longer: its NaN checks)."""
    n = d.shape[0]
    fill = np.where(np.arange(n)[:, None] % 2 == 0, 1e3, -1e3).astype(d.dtype)
    filled = np.ascontiguousarray(np.where(ok, d, fill).T)
    return np.partition(filled, n // 2, axis=1)[:, n // 2]


def _roughness_um(surface: SurfaceMap, off_um: FloatArray | None) -> float:
    """The B-scan-to-B-scan roughness of the surface: the rms over B-scans of the median over
    their A-scans of the depth's second difference along y (µm). Motion adds it to every
    A-scan of a B-scan; each A-scan row's own shape is smooth; the median takes out the
    per-A-scan noise."""
    step = max(1, surface.shape[0] // _ROWS)
    z = surface.depth_mm[::step] * 1000.0
    if off_um is not None:
        z = z - off_um[None, :]
    valid = surface.k_index[::step] >= 0
    d2 = z[:, 2:] - 2.0 * z[:, 1:-1] + z[:, :-2]
    ok = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2] & (np.abs(d2) < 1000.0 * _ROUGH_MAX_MM)
    good = ok.sum(axis=0) >= max(8, _MIN_PAIR_SHARE * z.shape[0])
    if not good.any():
        return 0.0
    med = _column_medians(d2, ok)[good]
    return float(np.sqrt(np.mean(med**2)))


def _smoother(surface: SurfaceMap, off_um: FloatArray, gain: float) -> bool:
    """Whether taking ``off_um`` off the B-scans makes the surface smoother from B-scan to
    B-scan (by ``gain``): a real motion's correction does; offsets that came of the
    view's shape (a sample dominating the B-scans, whose median step changes population from
    one B-scan to the next) roughen it (a window on the fly: 0.5 µm rms read, not motion)."""
    return _roughness_um(surface, off_um) <= (1.0 - gain) * _roughness_um(surface, None)


def corrected(surface: SurfaceMap, off_um: npt.NDArray[np.float64]) -> SurfaceMap:
    """Each B-scan's depths moved back by its offset."""
    depth = surface.depth_mm - off_um[None, :] / 1000.0
    return dataclasses.replace(surface, depth_mm=depth)
