"""Which implementation the segmentation and the platform's plane run: ``fast`` (the numba
twins under ``fast/``; plain where numba is missing) or ``plain`` (numpy / scipy, their
oracles): the same results. One switch for both, in a module of its own so that neither
imports the other for it (a test sets ``SEGMENTATION``)."""

from __future__ import annotations

from typing import Literal

from server.estimation.fast.jit import available

Implementation = Literal["fast", "plain"]
SEGMENTATION: Implementation = "fast"
"""``segment``'s image operations and the plane fit under it."""


def segmentation_is_fast() -> bool:
    return SEGMENTATION == "fast" and available
