"""The B-scan-to-B-scan steps of the surface (``motion.offsets_um``) in one pass a round
(issue 27): numpy's version builds the float32 depth map, the differences, three masks, a
filled copy and its transpose, twice (~0.6 ms on the full grid, every scan, with the two
partitions). Here one pass a round writes the filled steps where numpy's partition reads
them (its SIMD selection: a scalar selection per pair in numba took 3 us a pair, 2.5 ms in
all, against numpy's 0.15 ms for the whole grid); ~0.25-0.4 ms in all. The same float32
operations (the thresholds compared as float32, as numpy compares a float32 array with a
Python float) and the same partitions of the same values: the same steps and counts to the
bit (``tests/estimation/test_steps_fast.py`` holds them to ``motion``'s numpy code)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

#: A missing value's stand-in, alternately above and below every step (``motion``'s fill).
_BIG = np.float32(1e3)


def _first(
    depth: Any, k_index: Any, step: int, max_step: Any, big: Any, d: Any, ok: Any, filled: Any
) -> None:
    """Per pair (j, j + 1) of B-scans (row j of the outputs), over every ``step``-th A-scan
    r: the depth step ``d``, whether it counts (both valid, under ``max_step``) and the step
    filled where not (+``big`` on even r, -``big`` on odd: ``motion``'s fill)."""
    n = d.shape[1]
    for j in range(d.shape[0]):
        for r in range(n):
            i = r * step
            v = np.float32(depth[i, j + 1]) - np.float32(depth[i, j])
            good = (k_index[i, j + 1] >= 0) & (k_index[i, j] >= 0) & (abs(v) < max_step)
            d[j, r] = v
            ok[j, r] = good
            filled[j, r] = v if good else (big if r % 2 == 0 else -big)


def _refined(d: Any, ok: Any, first: Any, refine: Any, big: Any, filled: Any, counts: Any) -> None:
    """The steps within ``refine`` of each pair's ``first`` median, filled as ``_first``'s,
    and how many there are."""
    n = d.shape[1]
    for j in range(d.shape[0]):
        c = 0
        for r in range(n):
            near = ok[j, r] & (abs(d[j, r] - first[j]) < refine)
            c += near
            filled[j, r] = d[j, r] if near else (big if r % 2 == 0 else -big)
        counts[j] = c


if available:
    _first = jit(_first)
    _refined = jit(_refined)


def bscan_steps(
    depth_mm: npt.NDArray[np.float64],
    k_index: npt.NDArray[np.int32],
    *,
    step: int,
    max_step_mm: float,
    refine_mm: float,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """(ny - 1,) each pair of B-scans' refined median step and how many A-scans it holds
    (``motion.offsets_um``'s ``steps`` and ``counts``), over every ``step``-th A-scan."""
    depth = np.ascontiguousarray(depth_mm, dtype=np.float64)
    k = np.ascontiguousarray(k_index)
    nx, ny = depth.shape
    n = len(range(0, nx, step))
    shape = (max(ny - 1, 0), n)
    d, ok, filled = (
        np.empty(shape, np.float32),
        np.empty(shape, np.bool_),
        np.empty(shape, np.float32),
    )
    _first(depth, k, int(step), np.float32(max_step_mm), _BIG, d, ok, filled)
    first = np.partition(filled, n // 2, axis=1)[:, n // 2]
    counts = np.empty(shape[0], np.int64)
    _refined(d, ok, first, np.float32(refine_mm), _BIG, filled, counts)
    return np.partition(filled, n // 2, axis=1)[:, n // 2], counts


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    t0 = time.perf_counter()
    if available:
        bscan_steps(
            np.zeros((4, 3)), np.zeros((4, 3), np.int32), step=2, max_step_mm=0.1, refine_mm=0.003
        )
    return time.perf_counter() - t0
