"""A table that swings by more than a plate level's half-thickness (``plate_motion``): its
plate's heights spread over the swing, peak at its two ends, and the levels split there, each
B-scan read from the nearest level and the swing lost (3, 5 and 8 µm rms read 1.1-1.6,
0.9-1.5 and 0.7-1.5 µm on the simulator's fly: low, and no measure of the swing, but never
as low as a still table's, which is what ``SUSPECT_UM`` asks of it).

The swing is read first from the plate's B-scan-to-B-scan steps (each A-scan row's plate
height in one B-scan less the last's: the plate is flat, so a step is the table's motion
plus a constant slope; a strip of tape's edge or the sample's foot are steps too large, left
out; the median over the rows), summed; what such a sum leaves (its steps' noise walks, ~0.3
µm over a half scan's 225 B-scans) lies well within a level, so passes in the usual levels
on the heights less it read each B-scan's offset absolutely again."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

__all__ = ["REREAD_UM", "SUSPECT_UM", "step_offsets", "swung"]

F64 = npt.NDArray[np.float64]
Reading = tuple[F64, F64]
"""Each B-scan's offset (mm) and its standard error (inf: unread)."""

#: The steps are read where the usual reading reads beyond this (µm rms; ``plate_motion``
#: asks it): a still table's 0.1-0.4; a swing beyond the levels, split into levels of its
#: own, 0.65-1.8 (2-8 µm rms on the fly and the slab, the half grid).
SUSPECT_UM = 0.5
#: A swing read from the steps beyond this rms (µm, less its linear part) is read again: a
#: still table's read 0.3-0.4 µm on the half grid, 0.45-0.62 on the full (their steps' noise
#: walks), and the usual reading holds a swing of up to ~1.5 µm rms (2 µm read 1.6-1.8).
REREAD_UM = 1.0
#: A step larger than this is an edge (a strip of tape 60 µm proud, the sample's foot), not
#: the table (mm: an 8 µm rms line at 10 Hz steps by up to 4 µm between B-scans 5 ms apart).
_STEP_MAX_MM = 0.02
#: A step is read from at least this many rows seeing the plate in both B-scans …
_MIN_ROWS = 5
#: … and a run of up to this many unread steps from their neighbours'.
_GAP = 4
#: The passes' reading is taken where it leaves the plate's A-scans this much closer to their
#: levels than the usual one (a swing's: 0.15 against 1.6 µm rms; a still table's: the same).
_CLOSER = 0.8
#: Passes at most, until one finds under this left (µm rms).
_PASSES = 4
_DONE_UM = 0.05


def step_offsets(r: F64, row: npt.NDArray[np.intp], col: npt.NDArray[np.intp], ny: int) -> F64:
    """(ny,) each B-scan's depth offset summed from the plate's steps between consecutive
    B-scans (``r``: heights, deeper > 0, of plate A-scans in rows ``row`` and B-scans
    ``col``); a step too few rows read is its neighbours' (the motion is smooth)."""
    grid = np.full((int(row.max()) + 1, ny), np.nan)
    grid[row, col] = r
    d = grid[:, 1:] - grid[:, :-1]
    d[~(np.abs(d) < _STEP_MAX_MM)] = np.nan  # NaN compares false: unseen steps out too
    n = np.count_nonzero(np.isfinite(d), axis=0)
    steps = np.zeros(ny - 1)
    ok = n >= _MIN_ROWS
    if ok.any():
        steps[ok] = np.nanmedian(d[:, ok], axis=0)
        # A short run of steps no row reads (a tape's edge across the field) from its
        # neighbours'; a long one, or one at an end, left at 0 (a guess would walk).
        b = np.arange(ny - 1)
        last = np.maximum.accumulate(np.where(ok, b, -1))
        nxt = np.minimum.accumulate(np.where(ok, b, ny - 1)[::-1])[::-1]
        short = ~ok & (last >= 0) & (nxt < ny - 1) & (nxt - last - 1 <= _GAP)
        steps[short] = np.interp(b[short], b[ok], steps[ok])
    return np.concatenate([[0.0], np.cumsum(steps)])


def swung(
    r: F64,
    row: npt.NDArray[np.intp],
    col: npt.NDArray[np.intp],
    ny: int,
    *,
    first: Reading | None,
    read: Callable[[F64], Reading | None],
    spread_um: Callable[[Reading], float],
    rms_um: Callable[[F64], float],
) -> Reading | None:
    """The reading of a swinging table, or ``first`` (the usual one, which the caller found
    beyond a still table's ``SUSPECT_UM``, or None) where the steps show no swing, or the
    passes leave the plate's A-scans not clearly closer to their levels than it does
    (``spread_um``: their rms once each B-scan is moved back by a reading). ``read``: a
    reading in the usual levels of the heights less a (ny,) offset; ``rms_um``: an offset's
    rms less its linear part."""
    shift = step_offsets(r, row, col, ny)
    if rms_um(shift) <= REREAD_UM:
        return first
    again: Reading | None = None
    for _ in range(_PASSES):
        now = read(shift)
        if now is None:
            break
        left, sigma = now
        on = np.isfinite(sigma)
        again = (np.where(on, shift + left, 0.0), sigma)
        if rms_um(np.where(on, left, 0.0)) < _DONE_UM:
            break
        shift = shift + np.where(on, left, 0.0)
    if again is None or (first is not None and spread_um(again) > _CLOSER * spread_um(first)):
        return first
    return again
