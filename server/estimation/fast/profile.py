"""The mean A-scan above the plate (``glass_floor.profile_above``) summed where its samples lie
(issue 27): the plain code gathers each window through an (n, reach) index array (4 MB for
3000 A-scans of 175 samples, a fresh allocation and its page faults every scan); this kernel
adds the same bytes into one int64 count per offset, the exact integers of the plain sum
(``tests/estimation/test_speed_oracles.py`` holds it to that oracle)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit


def _window_sums(flat: Any, starts: Any, reach: int, out: Any) -> None:
    """``out[o]`` += ``flat[s - o]`` for each start s and offset o < ``reach``. Eight windows at
    a time, each read forward: the A-scans lie far apart in a volume just read through (out
    of the caches), and one window read backwards at a time left one or two cache misses in
    flight (0.68 ms for 3000 windows of 176 bytes on the full grid; four at a time 0.22 ms
    on a quiet machine, eight ~15 % less than four, measured cold: 0.37 against 0.43 ms). The
    sums are integers: any order gives the same ones."""
    for o in range(reach):
        out[o] = 0
    n = starts.shape[0]
    last = reach - 1
    a = 0
    while a + 8 <= n:
        s0, s1 = starts[a] - last, starts[a + 1] - last
        s2, s3 = starts[a + 2] - last, starts[a + 3] - last
        s4, s5 = starts[a + 4] - last, starts[a + 5] - last
        s6, s7 = starts[a + 6] - last, starts[a + 7] - last
        for q in range(reach):
            v = np.int64(flat[s0 + q]) + np.int64(flat[s1 + q])
            v += np.int64(flat[s2 + q]) + np.int64(flat[s3 + q])
            v += np.int64(flat[s4 + q]) + np.int64(flat[s5 + q])
            v += np.int64(flat[s6 + q]) + np.int64(flat[s7 + q])
            out[last - q] += v
        a += 8
    for b in range(a, n):
        s = starts[b] - last
        for q in range(reach):
            out[last - q] += np.int64(flat[s + q])


if available:
    _window_sums = jit(_window_sums)


def window_sums(
    flat: npt.NDArray[np.integer[Any]],
    starts: npt.NDArray[np.intp],
    reach: int,
) -> npt.NDArray[np.int64]:
    """(reach,) the sum over ``starts`` of ``flat[s - o]`` for o in 0 .. reach - 1 (each
    s - reach + 1 >= 0: the caller's windows lie within the array)."""
    out = np.empty(reach, np.int64)
    _window_sums(flat, np.ascontiguousarray(starts, dtype=np.int64), int(reach), out)
    return out


def warm_up() -> float:
    """Compile (or load) the kernel for uint8 and uint16 volumes; seconds."""
    t0 = time.perf_counter()
    if available:
        for dtype in (np.uint8, np.uint16):
            window_sums(np.arange(8, dtype=dtype), np.array([5, 7]), 3)
    return time.perf_counter() - t0
