"""One memory pass per A-scan for ``surface.extract_surface`` (issue 11 point 3).

The plain implementation (``surface_plain``) is vectorised numpy: a
comparison pass, an ``argmax`` pass and then window gathers, a retry of the A-scans whose
first candidate was an isolated bright voxel over their whole depth, and the peak's
refinement over temporaries — about 10 passes over the volume or over large per-A-scan
arrays. This kernel reads each A-scan once, front to back, and stops where the plain code's
verdict is settled: the first sample above the threshold (found 32 samples at a time with a
branch-free max that LLVM vectorises), the run / strong test from there, the peak's
parabola in bytes, the clipped-peak run and the saturation and streak tests, exactly as the
plain code decides them (it stays the oracle: ``tests/estimation/test_surface_fast.py``).

The onset search itself, and the numba decoration all the servo's kernels share:
``surface_onset``.

Why numba and not more numpy: the work per A-scan is data-dependent (where the first run
starts, whether the candidate is a lone voxel, whether the peak is clipped), which numpy can
only express as whole-volume masks and gathers; a loop per A-scan touches each byte once.

Threads: ``nogil`` kernels over slices of A-scans on the surface module's thread pool, not
``parallel=True``: numba's default (workqueue) threading layer aborts the process when two
Python threads launch parallel kernels at once (the server's loop and a request making a
reference), and the pool honours ``workers``. The calling thread takes slices as well
(``_shared``). The slices are even work on the bench scene (22 500 A-scans each: 0.9-1.1 ms
on one thread, with or without the sample).

Cache: ``cache=True`` stores the compiled kernels next to this module, or, where the package
is read-only, in numba's user-wide cache (``NUMBA_CACHE_DIR``, else ``~/.cache/numba``); where
neither is writable it compiles in memory, every process. The cache knows a kernel by its own
file's stamp only: a change to a helper it inlines from another module (``onset``) is not
seen by a cached ``_kernel`` until this file changes too (edit both). ``warm_up()`` compiles
(or loads) the kernels and says how long it took, so that a benchmark keeps it out of its
runs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit
from server.estimation.fast.onset import _first_above, _first_above_words, words_of

#: The peak window's samples as ``surface._PEAK_WINDOW`` sets them (``window``): a constant
#: count for the saturation's loop (a run-time one took ~4 % more CPU time on a full rig
#: volume; another window takes the general loop).
_WINDOW = 8
#: Fewest A-scans per slice handed to a thread (a call costs a few microseconds).
_MIN_SLICE = 2048


def _detection(row: Any, kf: int, threshold: int, run: int, strong: int) -> int:
    """The first sample from ``kf`` (the first above the threshold) that starts a run of
    ``run`` samples above it, or is above ``strong`` (< 0: none); -1: no detection (the
    plain code's ``_detect`` and its retry through ``_detections``)."""
    nz = row.shape[0]
    p = kf
    while p >= 0:
        if strong >= 0 and row[p] > strong:
            return p
        if p + run <= nz:
            ok = True
            for q in range(p + 1, p + run):
                if row[q] <= threshold:
                    ok = False
                    break
            if ok:
                return p
        p = _first_above(row, p + 1, threshold) if p + 1 < nz else -1
    return -1


def _crossing(row: Any, k: int, threshold: int) -> float:
    """The threshold's crossing between samples k-1 and k (k > 0), as ``_detect`` has it
    (numpy's inf / nan of a zero denominator included)."""
    v0 = float(row[k - 1])
    v1 = float(row[k])
    num = threshold + 0.5 - v0
    den = v1 - v0
    if den == 0.0:  # numpy: x / 0 is ±inf, clipped to 0 or 1; 0 / 0 is NaN, taken as 1
        return k - 0.5 + (0.0 if num < 0.0 else 1.0)
    return k - 0.5 + min(max(num / den, 0.0), 1.0)


def _peak_within(flat1: Any, start: int, k: int, width: int, top: int, reach: int) -> float:
    """``_peak`` for a window of samples ``start`` .. ``start + width - 1`` of ``flat1`` that
    lies within the A-scan: the same comparisons on the samples themselves (integers, as the
    window's floats hold them exactly) and the same float arithmetic on its three samples,
    without the window's copy."""
    last = min(reach + 1, width - 2)
    j = last
    for c in range(1, last + 1):
        if flat1[start + c] >= flat1[start + c + 1]:
            j = c
            break
    for c in range(1, width):
        if flat1[start + c] >= top:
            j = c
            break
    lo = float(flat1[start + j - 1])
    mid = float(flat1[start + j])
    hi = float(flat1[start + j + 1]) if j + 1 < width else mid
    den = lo - 2.0 * mid + hi
    delta = 0.5 * (lo - hi) / den if den < 0.0 else 0.0
    run = 0
    for c in range(j, width):
        if flat1[start + c] >= top:
            run += 1
        else:
            break
    if run >= 2:  # a clipped peak: the centre of its run of top values
        return (k + j - 1) + run / 2.0
    return (k + j - 1) + 0.5 + min(max(delta, -0.5), 0.5)


def _peak(
    flat1: Any, a: int, nz: int, k: int, moved: bool, chunk_end: int, top: int, reach: int, w: Any
) -> float:
    """``surface_plain._peak_position`` for one A-scan ``a`` (detection k > 0) from its window of
    samples k-1 .. k+W-2 (W = len(w)) as the plain code reads it: zero past the A-scan's end
    where the detection moved (a retried A-scan, ``_gather``), else the chunk-wide gather's
    samples there (the next A-scans', clipped at ``chunk_end``, the flat index where the
    plain code's chunk ends)."""
    width = w.shape[0]
    if k - 1 + width <= nz:  # the window within the A-scan: both gathers read its samples
        return _peak_within(flat1, a * nz + k - 1, k, width, top, reach)
    start = a * nz + k - 1
    for c in range(width):
        if moved:
            w[c] = flat1[start + c] if k - 1 + c < nz else 0.0
        else:
            w[c] = flat1[min(start + c, chunk_end - 1)]
    # The first local maximum within ``reach`` samples of the detection; a clipped peak's
    # first top sample wherever it starts in the window.
    last = min(reach + 1, width - 2)
    j = last
    for c in range(1, last + 1):
        if w[c] >= w[c + 1]:
            j = c
            break
    for c in range(1, width):
        if w[c] >= top:
            j = c
            break
    lo = w[j - 1]
    mid = w[j]
    hi = w[j + 1] if j + 1 < width else mid
    den = lo - 2.0 * mid + hi
    delta = 0.5 * (lo - hi) / den if den < 0.0 else 0.0
    run = 0
    for c in range(j, width):
        if w[c] >= top:
            run += 1
        else:
            break
    if run >= 2:  # a clipped peak: the centre of its run of top values
        return (k + j - 1) + run / 2.0
    return (k + j - 1) + 0.5 + min(max(delta, -0.5), 0.5)


def _streak(row: Any, probes: Any, i: int, threshold: int, limit: float) -> bool:
    """More than ``limit`` of the (ascending) probe depths above the threshold, counting
    from probe ``i``, the first at or below the first sample above the threshold (those
    above it count nothing). The count stops once its verdict is settled: below a surface
    deep in the A-scan (too few probes left to make a streak) nothing is read at all."""
    n = probes.shape[0]
    count = 0
    while i < n:
        if count > limit or count + (n - i) <= limit:
            break
        if row[probes[i]] > threshold:
            count += 1
        i += 1
    return count > limit


def _clipped_run(row: Any, top: int, min_run: int, window: int, start: int) -> tuple[int, float]:
    """``surface_plain._clipped_peak`` for one A-scan: the first run of ``min_run`` samples at
    ``top`` (-1: none) and its centre, the run counted over at most ``window`` samples; none
    starts before ``start`` (the first sample above the threshold, where the top is above it:
    every sample before is below the top)."""
    nz = row.shape[0]
    count = 0
    for p in range(start, nz):
        if row[p] >= top:
            count += 1
            if count >= min_run:
                first = p - min_run + 1
                length = 0
                for d in range(window):
                    if first + d < nz and row[first + d] >= top:
                        length += 1
                    else:
                        break
                return first, first + length / 2.0
        else:
            count = 0
    return -1, 0.0


# One function of ~85 lines on purpose (issue 25): split into inlined helpers (the artefact
# tests, the run's peak, the chunk's end; numba's IR inlining, ``jit(inline=True)``) it gave
# the same surface bit for bit but took ~2 % more CPU time. Measured on a full rig volume,
# one thread, 10 alternating processes of 60 calls each (median of their minima / medians):
# as it is 9.13 / 9.33 ms (an identical copy 9.13 / 9.29), split 9.34 / 9.58, the artefact
# tests left in place 9.29 / 9.51. A third of its lines is its signature (28 flat arguments).
def _kernel(
    flat: Any,
    flat1: Any,
    lo: int,
    hi: int,
    threshold: int,
    run: int,
    strong: int,
    top: int,
    saturated_samples: int,
    probes: Any,
    probe_from: Any,
    streak_limit: float,
    peak: bool,
    reach: int,
    window: int,
    clipped_min_run: int,
    chunk_rows: int,
    words: Any,
    use_words: bool,
    add: Any,
    high: bool,
    dz_mm: float,
    k_out: Any,
    depth_out: Any,
    peak_out: Any,
    rejected_out: Any,
    w: Any,
) -> None:
    """A-scans ``lo`` .. ``hi`` - 1 of ``flat`` (n, nz) into the result's arrays: the
    detection's first sample (-1: none), its depth (mm; NaN: none), its peak, whether it was
    rejected, straight into them (one (n, 3) array unpacked afterwards had been faster while
    the helpers were called, not inlined)."""
    n, nz = flat.shape
    nan = np.nan
    for a in range(lo, hi):
        k_out[a] = -1
        depth_out[a] = nan
        peak_out[a] = 0
        rejected_out[a] = False
        row = flat[a]
        if use_words:
            kf = _first_above_words(row, words[a], threshold, add, high)
        else:
            kf = _first_above(row, 0, threshold)
        if kf < 0:
            continue
        k = _detection(row, kf, threshold, run, strong)
        if k < 0:
            continue
        # Saturation counted from the first candidate, the streak over the probe depths.
        rej = False
        if saturated_samples > 0:
            ns = 0
            if kf + _WINDOW <= nz and window == _WINDOW:  # a constant count: unrolled, vectorised
                for q in range(kf, kf + _WINDOW):
                    ns += row[q] >= top
            else:
                for q in range(kf, min(kf + window, nz)):
                    ns += row[q] >= top
            rej = ns >= saturated_samples
        if streak_limit >= 0.0 and not rej:
            rej = _streak(row, probes, probe_from[kf], threshold, streak_limit)
        if rej:
            if clipped_min_run > 0:
                first, centre = _clipped_run(
                    row, top, clipped_min_run, window, kf if top > threshold else 0
                )
                if first >= 0:
                    k_out[a] = first
                    depth_out[a] = centre * dz_mm
                    peak_out[a] = top
                    continue
            rejected_out[a] = True
            continue
        value = row[k]
        for q in range(k + 1, min(k + run, nz)):
            value = max(value, row[q])
        k_out[a] = k
        peak_out[a] = value
        if k == 0:
            depth_out[a] = 0.0
        elif peak:
            chunk_end = a * nz + nz + window  # far enough: the window ends in the A-scan
            if k + window > nz:  # it reads past the A-scan's end: where the plain chunk ends
                chunk_end = min((a // chunk_rows + 1) * chunk_rows, n) * nz
            depth_out[a] = _peak(flat1, a, nz, k, k != kf, chunk_end, top, reach, w) * dz_mm
        else:
            depth_out[a] = _crossing(row, k, threshold) * dz_mm


if available:
    _detection = jit(_detection, inline=True)
    _crossing = jit(_crossing, inline=True)
    _peak_within = jit(_peak_within, inline=True)
    _peak = jit(_peak, inline=True)
    _streak = jit(_streak, inline=True)
    _clipped_run = jit(_clipped_run, inline=True)
    _kernel = jit(_kernel)


def detect(
    flat: npt.NDArray[np.uint8] | npt.NDArray[np.uint16],
    *,
    threshold: int,
    run_length: int,
    strong_threshold: int | None,
    top: int,
    saturated_samples: int,
    probes: npt.NDArray[np.intp],
    streak_fraction: float | None,
    peak: bool,
    reach: int,
    window: int,
    clipped_min_run: int,
    chunk_rows: int,
    workers: int,
    pool: ThreadPoolExecutor | None,
    dz_mm: float = 1.0,
) -> tuple[
    npt.NDArray[np.int32], npt.NDArray[np.float64], npt.NDArray[np.uint16], npt.NDArray[np.bool_]
]:
    """Per A-scan of a C-contiguous (n, nz) volume: the detection's first sample (-1: none),
    its depth (its position in voxels times ``dz_mm``; NaN: none), its peak, whether it was
    rejected (``clipped_min_run`` > 0: a
    rejected A-scan keeps a clipped peak's run of at least that many top samples); the
    arguments as ``surface.extract_surface`` derives them. ``workers`` > 1 needs ``pool``."""
    n = flat.shape[0]
    k = np.empty(n, np.int32)
    depth = np.empty(n, np.float64)
    peak_value = np.empty(n, np.uint16)
    rejected = np.empty(n, np.bool_)
    limit = -1.0 if streak_fraction is None else float(streak_fraction) * len(probes)
    probes = np.ascontiguousarray(probes, dtype=np.intp)  # ascending (np.unique's)
    args = (
        flat,
        flat.reshape(-1),
        int(threshold),
        int(run_length),
        -1 if strong_threshold is None else int(strong_threshold),
        int(top),
        int(saturated_samples),
        probes,
        np.searchsorted(probes, np.arange(flat.shape[1] + 1)),  # the first probe at or below k
        limit,
        bool(peak),
        int(reach),
        int(window),
        int(clipped_min_run),
        int(chunk_rows),
        *words_of(flat, int(threshold)),
        float(dz_mm),
        k,
        depth,
        peak_value,
        rejected,
    )

    def part(lo: int, hi: int) -> None:
        _kernel(args[0], args[1], lo, hi, *args[2:], np.empty(window + 1, np.float64))

    if workers <= 1 or pool is None or n < 2 * _MIN_SLICE:
        part(0, n)
    else:
        # A few slices per thread: A-scans without a surface are read to their end, so
        # equal slices of the grid are not equal work.
        step = max(_MIN_SLICE, -(-n // (4 * workers)))
        _shared([(lo, min(lo + step, n)) for lo in range(0, n, step)], part, workers, pool)
    return k, depth, peak_value, rejected


def _shared(
    slices: list[tuple[int, int]],
    part: Callable[[int, int], None],
    workers: int,
    pool: ThreadPoolExecutor,
) -> None:
    """``part`` of every slice, taken in turn by the calling thread and ``workers`` - 1 of the
    pool's: the caller works instead of waiting (one thread fewer to wake, and where the
    pool's threads find no free core, it does the slices they do not reach; no deadlock where
    the pool's threads are all busy, a caller among them)."""
    queue = iter(slices)
    lock = threading.Lock()

    def drain() -> None:
        while True:
            with lock:
                nxt = next(queue, None)
            if nxt is None:
                return
            part(*nxt)

    helpers = [pool.submit(drain) for _ in range(workers - 1)]
    try:
        drain()
    finally:
        for f in helpers:
            # One not started yet has nothing left to do: called off, not waited for (a
            # pool thread that a loaded machine had not woken yet, or none free at all).
            if not f.cancel():
                f.result()


def warm_up() -> float:
    """Compile (or load from the cache) the kernels for uint8 and uint16 volumes and both
    depth modes; seconds taken (0.0 without numba)."""
    if not available:
        return 0.0
    t0 = time.perf_counter()
    for dtype in (np.uint8, np.uint16):
        flat = np.zeros((4, 16), dtype)
        flat[:, 5:9] = 200
        for peak in (False, True):
            detect(
                flat,
                threshold=90,
                run_length=2,
                strong_threshold=None,
                top=int(np.iinfo(dtype).max),
                saturated_samples=2,
                probes=np.arange(0, 16, 4),
                streak_fraction=0.5,
                peak=peak,
                reach=4,
                window=8,
                clipped_min_run=2,
                chunk_rows=2,
                workers=1,
                pool=None,
            )
    return time.perf_counter() - t0
