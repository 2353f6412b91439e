"""The reference check's parts (issue 26): pieces of an en-face mask, and the warning's rules."""

from __future__ import annotations

import numpy as np

from server.services.reference_check import check_reference, fragments

GRID = {"shape_xy": (40, 40), "voxel_size_um": (20.0, 20.0, 5.0)}


def _patch(i0: int, j0: int, n: int) -> np.ndarray:
    """Points at the centres of an n x n patch of A-scans from (i0, j0), z 1 mm."""
    i, j = np.meshgrid(np.arange(i0, i0 + n), np.arange(j0, j0 + n), indexing="ij")
    return np.stack([(i.ravel() + 0.5) * 0.02, (j.ravel() + 0.5) * 0.02, np.ones(n * n)], 1)


def test_fragments_counts_pieces_not_speckle() -> None:
    one = _patch(2, 2, 10)
    assert fragments(one, **GRID) == 1
    two = np.vstack([one, _patch(25, 25, 6)])
    assert fragments(two, **GRID) == 2
    diagonal = np.vstack([_patch(0, 0, 3), _patch(3, 3, 3)])  # corners touch: one piece
    assert fragments(diagonal, **GRID) == 1
    speckle = np.vstack([one, _patch(30, 5, 1), _patch(35, 35, 1)])  # lone A-scans
    assert fragments(speckle, **GRID) == 1
    assert fragments(np.zeros((0, 3)), **GRID) == 0


def test_the_warning_names_the_counts_and_the_baseline() -> None:
    first = check_reference(
        surface_points=760, fragments_now=1, previous_id=None, previous_points=None,
        previous_fragments=None,
    )  # fmt: skip
    assert first.ok and first.coverage_ratio is None and first.warning is None
    dim = check_reference(
        surface_points=316, fragments_now=1, previous_id=7, previous_points=760,
        previous_fragments=1,
    )  # fmt: skip
    assert not dim.ok and dim.coverage_ratio == 316 / 760
    assert dim.warning is not None
    assert "316 surface points, 42 % of the 760 its last reference (biopsy 7)" in dim.warning
    broken = check_reference(
        surface_points=700, fragments_now=4, previous_id=7, previous_points=760,
        previous_fragments=1,
    )  # fmt: skip
    assert not broken.ok and broken.warning is not None and "in 4 pieces" in broken.warning
    fine = check_reference(
        surface_points=690, fragments_now=2, previous_id=7, previous_points=760,
        previous_fragments=1,
    )  # fmt: skip
    assert fine.ok and fine.warning is None
