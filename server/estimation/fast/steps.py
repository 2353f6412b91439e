"""The B-scan-to-B-scan steps of the surface (``motion.offsets_um``) in one pass per pair of
B-scans (issue 27): numpy's version builds the float32 depth map, the differences, three
masks, a filled copy and its transpose, twice, and partitions each (~0.6 ms on the full
grid, every scan). Here each pair's column is filled and its median selected in a small
buffer. The same float32 operations (the thresholds compared as float32, as numpy compares a
float32 array with a Python float) and the same order statistic: the same steps and counts
to the bit (``tests/estimation/test_steps_fast.py`` holds them to ``motion``'s numpy code)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

#: A missing value's stand-in, alternately above and below every step (``motion``'s fill).
_BIG = np.float32(1e3)


def _select(a: Any, n: int, k: int) -> Any:
    """The k-th smallest of ``a[:n]`` (reordering it; no NaN): Wirth's selection."""
    lo, hi = 0, n - 1
    while lo < hi:
        x = a[k]
        i, j = lo, hi
        while True:
            while a[i] < x:
                i += 1
            while x < a[j]:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
            if i > j:
                break
        if j < k:
            lo = i
        if k < i:
            hi = j
    return a[k]


def _steps(
    depth: Any,
    k_index: Any,
    step: int,
    max_step: Any,
    refine: Any,
    big: Any,
    d: Any,
    ok: Any,
    buf: Any,
    steps: Any,
    counts: Any,
) -> None:
    """Per pair (j, j + 1) of B-scans, over every ``step``-th A-scan: the median of the depth
    steps under ``max_step`` (the missing ones filled alternately with +-``big``), then the
    median and count of those within ``refine`` of it."""
    nx, ny = depth.shape
    n = d.shape[0]
    half = n // 2
    for j in range(ny - 1):
        for r, i in enumerate(range(0, nx, step)):
            v = np.float32(depth[i, j + 1]) - np.float32(depth[i, j])
            good = (k_index[i, j + 1] >= 0) & (k_index[i, j] >= 0) & (abs(v) < max_step)
            d[r] = v
            ok[r] = good
            fill = big if r % 2 == 0 else -big
            buf[r] = v if good else fill
        first = _select(buf, n, half)
        c = 0
        for q in range(n):
            near = ok[q] & (abs(d[q] - first) < refine)
            c += near
            fill = big if q % 2 == 0 else -big
            buf[q] = d[q] if near else fill
        steps[j] = _select(buf, n, half)
        counts[j] = c


if available:
    _select = jit(_select, inline=True)
    _steps = jit(_steps)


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
    steps = np.empty(max(ny - 1, 0), np.float32)
    counts = np.empty(max(ny - 1, 0), np.int64)
    _steps(
        depth,
        k,
        int(step),
        np.float32(max_step_mm),
        np.float32(refine_mm),
        _BIG,
        np.empty(n, np.float32),
        np.empty(n, np.bool_),
        np.empty(n, np.float32),
        steps,
        counts,
    )
    return steps, counts


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    t0 = time.perf_counter()
    if available:
        bscan_steps(
            np.zeros((4, 3)), np.zeros((4, 3), np.int32), step=2, max_step_mm=0.1, refine_mm=0.003
        )
    return time.perf_counter() - t0
