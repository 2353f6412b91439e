"""Binary dilation and closing of a 2D mask by the 4-neighbour cross, in numba (issue 27):
``pca``'s shared support dilates the laid cloud's footprint each trimming round and closes it
each weighting round (``pca_support``); scipy's took ~0.1-0.15 ms a call (eight an estimate on
the full preset's fly), most of it its set-up. Boolean, so scipy's answer to the bit
(``binary_dilation(mask, cross, iterations=k)``, ``binary_closing(mask, cross)``: outside the
mask is empty for both; ``tests/estimation/test_pca_support.py`` compares them)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from server.estimation.fast.jit import available, jit

BoolArray = npt.NDArray[np.bool_]


def _dilate(src: Any, out: Any) -> None:
    """``out``: ``src`` dilated once by the cross."""
    nx, ny = src.shape
    for i in range(nx):
        for j in range(ny):
            v = src[i, j]
            if not v and i > 0:
                v = src[i - 1, j]
            if not v and i + 1 < nx:
                v = src[i + 1, j]
            if not v and j > 0:
                v = src[i, j - 1]
            if not v and j + 1 < ny:
                v = src[i, j + 1]
            out[i, j] = v


def _erode(src: Any, out: Any) -> None:
    """``out``: ``src`` eroded once by the cross, beyond its edges empty."""
    nx, ny = src.shape
    for i in range(nx):
        for j in range(ny):
            out[i, j] = (
                src[i, j]
                and i > 0
                and src[i - 1, j]
                and i + 1 < nx
                and src[i + 1, j]
                and j > 0
                and src[i, j - 1]
                and j + 1 < ny
                and src[i, j + 1]
            )


if available:
    _dilate = jit(_dilate)
    _erode = jit(_erode)


def dilate(mask: BoolArray, *, iterations: int) -> BoolArray:
    """scipy's ``binary_dilation(mask, cross, iterations=iterations)`` (iterations >= 1)."""
    src = np.ascontiguousarray(mask, dtype=np.bool_)
    a, b = np.empty_like(src), np.empty_like(src)
    _dilate(src, a)  # the caller's mask is never written
    for _ in range(iterations - 1):
        _dilate(a, b)
        a, b = b, a
    return a


def close(mask: BoolArray) -> BoolArray:
    """scipy's ``binary_closing(mask, cross)``: dilated, then eroded."""
    a = dilate(mask, iterations=1)
    out = np.empty_like(a)
    _erode(a, out)
    return out


def warm_up() -> float:
    """Compile (or load) the kernels; seconds."""
    t0 = time.perf_counter()
    if available:
        close(np.eye(3, dtype=bool))
    return time.perf_counter() - t0
