"""The plate's flat levels (``plate_motion._levels``) as numba kernels (issue 27): the heights'
histogram by direct bin lookup instead of ``np.histogram``'s sort of all ~30 000 heights
(~0.3 ms), and each level's median by selection on one gathered copy instead of two masks
and a sort per level. The same counts as ``np.histogram`` on the same edges (each height
checked against the edges themselves: ``edges[b] <= h < edges[b + 1]``, the last bin closed)
and the same medians (order statistics are exact; an even count's middle pair averaged as
``np.median`` does, ``(a + b) / 2``): the same levels to the bit,
``tests/estimation/test_speed_oracles.py`` holds them to the plain code. Caching as
``surface_fast``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

F64 = npt.NDArray[np.float64]

#: A median's buckets over its heights' span (2 µm / 4096: a handful of heights a bucket).
_BUCKETS = 4096


def _histogram(h: Any, edges: Any, bin_mm: float, counts: Any) -> None:
    """``np.histogram(h, bins=edges)``'s counts into ``counts`` (len(edges) - 1,), zeroed here:
    a height's bin guessed from the uniform step, then settled against the edges."""
    nb = counts.shape[0]
    for b in range(nb):
        counts[b] = 0
    if nb == 0:  # one edge (every height within a bin's width of the lowest): no bin at all
        return  # (a bin index of nb - 1 = -1 wrapped and wrote before ``counts``: the heap)
    e0, e1, inv = edges[0], edges[nb], 1.0 / bin_mm
    for i in range(h.shape[0]):
        x = h[i]
        if not (x >= e0 and x <= e1):
            continue
        k = min(max(int((x - e0) * inv), 0), nb - 1)
        while k > 0 and x < edges[k]:
            k -= 1
        while k < nb - 1 and x >= edges[k + 1]:
            k += 1
        counts[k] += 1


def _select(buf: Any, lo: int, hi: int, k: int) -> float:
    """The k-th smallest of ``buf[lo:hi]`` (reorders it): quickselect, median of three."""
    while hi - lo > 1:
        mid = (lo + hi - 1) // 2
        a, b, c = buf[lo], buf[mid], buf[hi - 1]
        pivot = max(min(a, b), min(max(a, b), c))
        i, j = lo, hi - 1
        while i <= j:
            while buf[i] < pivot:
                i += 1
            while buf[j] > pivot:
                j -= 1
            if i <= j:
                buf[i], buf[j] = buf[j], buf[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j + 1
        elif k >= i:
            lo = i
        else:
            return float(buf[k])
    return float(buf[lo])


def _median(buf: Any, n: int, lo: float, scale: float, hist: Any, tmp: Any) -> float:
    """``np.median`` of ``buf[:n]``, values from ``lo`` on: the values bucketed by
    ``int((x - lo) · scale)`` (monotone in x, so a bucket's values all lie above the one
    before's) into ``hist``, then only the middle's bucket selected in ``tmp`` (a quickselect
    of all ~30 000 mispredicts half its comparisons: 0.3 ms)."""
    nb = hist.shape[0]
    for b in range(nb):
        hist[b] = 0
    for q in range(n):
        hist[min(max(int((buf[q] - lo) * scale), 0), nb - 1)] += 1
    k = n // 2
    below = 0
    b = 0
    while below + hist[b] <= k:
        below += hist[b]
        b += 1
    c = 0
    lower = -np.inf  # the largest value of the buckets below: rank ``below`` - 1
    for q in range(n):
        x = buf[q]
        bq = min(max(int((x - lo) * scale), 0), nb - 1)
        if bq == b:
            tmp[c] = x
            c += 1
        elif bq < b and x > lower:
            lower = x
    upper = _select(tmp, 0, c, k - below)
    if n % 2 == 1:
        return upper
    if k - below > 0:  # the next smaller in the same bucket: the largest the select left below
        lower = tmp[0]
        for i in range(1, k - below):
            lower = max(lower, tmp[i])
    return (lower + upper) / 2.0


def _assign(
    h: Any,
    edges: Any,
    order: Any,
    counts: Any,
    min_n: float,
    half_mm: float,
    out: Any,
    buf: Any,
    left: Any,
    hist: Any,
    tmp: Any,
) -> int:
    """``plate_motion._levels``' loop over the bins in ``order`` (most heights first): each
    level's median of the heights not yet assigned within ``half_mm`` of its bin's centre,
    then those within ``half_mm`` of that median assigned it (``out``: NaN where none).
    ``left``: scratch, the indices of the heights not yet assigned, compacted after each
    level (the plain code's ``~done`` masks every height for every bin). Heights assigned."""
    n = h.shape[0]
    for i in range(n):
        left[i] = i
    n_left = n
    for t in range(order.shape[0]):
        b = order[t]
        if counts[b] < min_n:
            break
        centre = 0.5 * (edges[b] + edges[b + 1])
        m = 0
        for q in range(n_left):
            x = h[left[q]]
            if abs(x - centre) < half_mm:
                buf[m] = x
                m += 1
        if m < min_n:
            continue
        lo = centre - half_mm
        med = _median(buf, m, lo, hist.shape[0] / (2.0 * half_mm), hist, tmp)
        kept = 0
        for q in range(n_left):
            i = left[q]
            if abs(h[i] - med) < half_mm:
                out[i] = med
            else:
                left[kept] = i
                kept += 1
        n_left = kept
    return n - n_left


if available:
    _histogram = jit(_histogram)
    _select = jit(_select, inline=True)
    _median = jit(_median, inline=True)
    _assign = jit(_assign)


def histogram(h: F64, edges: F64, bin_mm: float) -> npt.NDArray[np.int64]:
    """``np.histogram(h, bins=edges)[0]`` for ``edges`` spaced ~``bin_mm`` apart."""
    counts = np.empty(len(edges) - 1, np.int64)
    _histogram(
        np.ascontiguousarray(h, np.float64), np.ascontiguousarray(edges, np.float64), bin_mm, counts
    )
    return counts


def assign(
    h: F64, edges: F64, counts: npt.NDArray[np.int64], min_n: float, half_mm: float
) -> tuple[F64, int]:
    """(n,) each height's level (NaN: none) and how many have one (``_assign``)."""
    h = np.ascontiguousarray(h, np.float64)
    out = np.full(len(h), np.nan)
    order = np.ascontiguousarray(np.argsort(counts)[::-1])
    edges = np.ascontiguousarray(edges, np.float64)
    done = _assign(
        h,
        edges,
        order,
        counts,
        min_n,
        half_mm,
        out,
        np.empty(len(h)),
        np.empty(len(h), np.intp),
        np.empty(_BUCKETS, np.int64),
        np.empty(len(h)),
    )
    return out, int(done)


def warm_up() -> float:
    """Compile (or load) the kernels; seconds."""
    t0 = time.perf_counter()
    if available:
        h = np.array([0.0, 0.001, 0.0015, 0.003, 0.0001, 0.0002])
        edges = np.arange(h.min(), h.max() + 0.002, 0.002)
        assign(h, edges, histogram(h, edges, 0.002), 1.0, 0.004)
    return time.perf_counter() - t0
