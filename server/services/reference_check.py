"""A reference's quality at acquisition: its surface against what the sample showed before.

A reference taken in a dimmer session (the scanner's brightness down, its noise floor up)
segments only the brightest part of the sample: the ant's gaster, 316 of its ~760 points,
and later jobs failed on it. The pose estimate alone does not tell (a part of a sample has a
PCA frame too), so each new reference is checked once, when it is acquired, against the
sample's previous reference: how many surface points it has (``coverage_ratio``: this
reference's points over the previous one's) and in how many pieces its surface lies seen
from above (``fragments``: connected components of the en-face mask, the A-scans with a
surface point). Far fewer points, or a surface broken into more pieces, is a warning in
words with a re-take offered; the reference is stored either way (the person decides).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from scipy import ndimage

#: A reference with fewer than this share of its predecessor's surface points is warned of:
#: between sessions of the simulator at ``rig`` realism (±6 dB brightness and noise floor)
#: the ant's points vary by 0.85–1.05x; a session ~10 dB dimmer keeps 0.6x, the issue's 0.42x.
MIN_COVERAGE_RATIO = 0.7
#: Components of fewer A-scans than this are speckle, not a piece of the surface.
MIN_FRAGMENT_ASCANS = 4
#: More pieces than the previous reference showed by at least this many is warned of.
EXTRA_FRAGMENTS = 2


@dataclasses.dataclass(frozen=True)
class ReferenceCheck:
    """A reference's surface against the sample's previous reference (stored with it)."""

    ok: bool
    """No warning: the surface is as complete as the previous reference's (or the first)."""
    surface_points: int
    """Points in its stored surface cloud (the biopsy's n_points)."""
    coverage_ratio: float | None
    """``surface_points`` over the previous reference's (None: the sample's first)."""
    fragments: int
    """Connected pieces of its surface seen from above (8-connected A-scans)."""
    previous_biopsy_id: int | None
    """The reference it was compared with (None: the sample's first)."""
    warning: str | None
    """Why it may be incomplete and what to do, in words (None when ok)."""


def fragments(
    points_mm: npt.ArrayLike,
    *,
    shape_xy: tuple[int, int],
    voxel_size_um: tuple[float, float, float],
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> int:
    """Connected components (8-connected, of at least ``MIN_FRAGMENT_ASCANS`` A-scans) of the
    en-face mask: the A-scans of the grid ``shape_xy`` that hold a point of ``points_mm``."""
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    nx, ny = shape_xy
    pitch = np.asarray(voxel_size_um[:2], dtype=np.float64) / 1000.0
    ij = np.floor((P[:, :2] - np.asarray(origin_mm[:2])) / pitch).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    mask = np.zeros((nx, ny), dtype=bool)
    mask[ij[inside, 0], ij[inside, 1]] = True
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return 0
    sizes = np.bincount(labels.ravel())[1:]
    return int(np.count_nonzero(sizes >= MIN_FRAGMENT_ASCANS))


def check_reference(
    *,
    surface_points: int,
    fragments_now: int,
    previous_id: int | None,
    previous_points: int | None,
    previous_fragments: int | None,
) -> ReferenceCheck:
    """The check of a new reference against the sample's previous one (``previous_*``: None
    for the sample's first reference, which nothing is compared with)."""
    if previous_id is None or previous_points is None or previous_points <= 0:
        return ReferenceCheck(True, surface_points, None, fragments_now, None, None)
    ratio = surface_points / previous_points
    why: list[str] = []
    if ratio < MIN_COVERAGE_RATIO:
        why.append(
            f"{surface_points} surface points, {100 * ratio:.0f} % of the {previous_points} "
            f"its last reference (biopsy {previous_id}) showed"
        )
    if previous_fragments is not None and fragments_now >= previous_fragments + EXTRA_FRAGMENTS:
        why.append(
            f"its surface in {fragments_now} pieces seen from above, where the last reference's "
            f"was in {previous_fragments}"
        )
    warning = None
    if why:
        warning = (
            f"This reference shows {' and '.join(why)}: the session may be dimmer or the "
            "sample partly out of view, and a repositioning to it may fail; take it again "
            "(and delete this one)"
        )
    return ReferenceCheck(
        ok=not why,
        surface_points=surface_points,
        coverage_ratio=ratio,
        fragments=fragments_now,
        previous_biopsy_id=previous_id,
        warning=warning,
    )
