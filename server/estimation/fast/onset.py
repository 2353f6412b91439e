"""The first sample above a threshold along an A-scan, the surface kernel's inner search
(``fast.surface``, issue 11 point 3).

The search reads blocks of ``_BLOCK`` samples by their maximum (a counted loop over a slice,
which LLVM vectorises), then locates the sample within the block that holds one: on uint8
volumes from the bytes as uint64 words (a byte-parallel comparison and the trailing zeros
of its mask), else by ``_SUB_BLOCK``-sample maxima and a byte loop.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from server.estimation.fast.jit import available, jit

if available:
    from numba.cpython.unsafe.numbers import trailing_zeros

#: Samples per step of the search for the first sample above the threshold, then per step
#: within the block that holds it: a max over a block vectorises; a byte loop with an early
#: exit does not (128 / 16 measured best of 32..256 on a full rig volume).
_BLOCK = 128
_SUB_BLOCK = 16
#: Bytes' low seven bits, high bits, ones (``_above_mask``'s lanes).
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH = np.uint64(0x8080808080808080)
_ONES = np.uint64(0x0101010101010101)


def _block_max(row: Any, p: int, size: int) -> Any:
    """The largest of samples p .. p+size-1 (the caller's p + size <= nz). A counted loop:
    LLVM vectorises it, which it does not for a loop with an early exit, nor for an index
    that may be negative; and with ``size`` a constant once inlined (``_BLOCK``,
    ``_SUB_BLOCK``) it unrolls into whole-register maxima (AVX-512: two loads a block), where
    a slice's run-time length took the vector loop's 16-byte remainder path for 128 samples
    (issue 27: the onset search on a full rig volume, one thread, 11.3 -> 7.3 ms)."""
    m = row[p]
    for q in range(size):
        m = max(m, row[p + q])
    return m


def _first_above(row: Any, start: int, threshold: int) -> int:
    """The first sample at or after ``start`` above ``threshold``, -1: none: by blocks of
    ``_BLOCK``, then ``_SUB_BLOCK``, then one by one (measured on a full rig volume, one
    thread: 14 ms, against 130 ms for the byte loop)."""
    nz = row.shape[0]
    p = start
    while p + _BLOCK <= nz:
        if _block_max(row, p, _BLOCK) > threshold:
            break
        p += _BLOCK
    while p + _SUB_BLOCK <= nz:
        if _block_max(row, p, _SUB_BLOCK) > threshold:
            break
        p += _SUB_BLOCK
    while p < nz:
        if row[p] > threshold:
            return p
        p += 1
    return -1


def _above_mask(word: Any, add: Any, high: bool) -> Any:
    """The high bit of each of the 8 bytes of ``word`` that is above the threshold t, none
    else (no carry crosses a byte: a low-7-bit value plus at most 127): t < 128: ``add`` =
    (127 - t) per byte, the sum's high bit set iff the low bits exceed t, or the byte's own
    (>= 128 > t); t >= 128: ``add`` = (255 - t), the high bit needed as well."""
    m = (word & _LOW7) + add
    return (m & word & _HIGH) if high else ((m | word) & _HIGH)


def _first_above_words(row: Any, words: Any, threshold: int, add: Any, high: bool) -> int:
    """``_first_above(row, 0, threshold)`` for a uint8 A-scan that ``words`` views as
    little-endian uint64: the block by its max (vectorised), then the first word with a byte
    above and that byte by its trailing zeros, instead of sub-block maxima and a byte loop
    (on a full rig volume, one thread: ~11 ms instead of ~13.5)."""
    nz = row.shape[0]
    p = 0
    while p + _BLOCK <= nz:
        if _block_max(row, p, _BLOCK) > threshold:
            for q in range(p >> 3, (p + _BLOCK) >> 3):
                m = _above_mask(words[q], add, high)
                if m != 0:
                    return 8 * q + int(trailing_zeros(m)) // 8  # type: ignore[call-arg]  # an intrinsic: its stub has the typing signature (typingctx, src)
        p += _BLOCK
    return _first_above(row, p, threshold)  # the tail, shorter than a block


if available:
    _block_max = jit(_block_max, inline=True)
    _first_above = jit(_first_above, inline=True)
    _above_mask = jit(_above_mask, inline=True)
    _first_above_words = jit(_first_above_words, inline=True)


def words_of(flat: Any, threshold: int) -> tuple[Any, bool, Any, bool]:
    """``_kernel``'s (words, use_words, add, high): the volume's bytes as uint64 words where
    that is possible (uint8, A-scans of whole words, little-endian), else none."""
    ok = (
        flat.dtype == np.uint8
        and flat.shape[1] % 8 == 0
        and flat.flags.c_contiguous
        and sys.byteorder == "little"
        and 0 <= threshold <= 255
    )
    if not ok:
        return np.zeros((1, 1), np.uint64), False, np.uint64(0), False
    high = threshold >= 128
    add = np.uint64((255 if high else 127) - threshold) * _ONES
    return flat.view(np.uint64), True, add, high
