"""The noise floor's byte histogram (``surface.noise_floor``) without its copy and its casts
(issue 27: the pipeline toward one memory pass).

The plain code takes every k-th A-scan of the volume (a strided view), flattens it (a copy
of ~0.5 M bytes), and ``np.bincount`` casts every byte to an ``intp`` first: ~1 ms a full
volume, a tenth of the whole ``pca`` estimate. This kernel counts the same A-scans' bytes
where they lie, into eight interleaved histograms (one counter array takes a load and a
store per byte that the next byte of the same level waits on), summed at the end. The same
counts as ``np.bincount``, trimmed as it is at the highest level present
(``tests/estimation/test_noise_floor_fast.py`` holds it to that oracle).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

#: Interleaved histograms: eight bytes in flight (4 and 16 were no faster, measured).
_LANES = 8


def _count_rows(flat: Any, step: int, out: Any) -> None:
    """Add the bytes of rows 0, step, 2·step … of ``flat`` (n, nz) uint8 to ``out``
    (_LANES, 256) int64, byte k of a row into lane k mod _LANES."""
    n, nz = flat.shape
    body = nz - nz % _LANES
    for a in range(0, n, step):
        row = flat[a]
        for k in range(0, body, _LANES):
            out[0, row[k]] += 1
            out[1, row[k + 1]] += 1
            out[2, row[k + 2]] += 1
            out[3, row[k + 3]] += 1
            out[4, row[k + 4]] += 1
            out[5, row[k + 5]] += 1
            out[6, row[k + 6]] += 1
            out[7, row[k + 7]] += 1
        for k in range(body, nz):
            out[0, row[k]] += 1


if available:
    _count_rows = jit(_count_rows)


def row_level_counts(flat: npt.NDArray[np.uint8], step: int) -> npt.NDArray[np.int64]:
    """``np.bincount(flat[::step].ravel())`` of a C-ordered (n, nz) uint8 array: the count of
    each byte value over every ``step``-th row, up to the highest value present."""
    data = np.asarray(flat)
    if data.dtype != np.uint8 or data.ndim != 2 or step < 1 or not data.flags.c_contiguous:
        raise ValueError("a C-ordered (n, nz) uint8 array and a step of at least 1")
    lanes = np.zeros((_LANES, 256), np.int64)
    _count_rows(data, int(step), lanes)
    counts = lanes.sum(axis=0)
    present = np.flatnonzero(counts)
    return counts[: present[-1] + 1 if len(present) else 0]


def warm_up() -> float:
    """Compile (or load) the kernel; seconds."""
    import time

    t0 = time.perf_counter()
    if available:
        row_level_counts(np.zeros((3, 9), np.uint8), 2)
    return time.perf_counter() - t0
