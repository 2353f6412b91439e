"""A ``converged`` the still scans earn together (issue 24): where the fast strategy's
verification ran out of scans without ``n_verify`` in a row within the tolerance
(``stalled``), the mean of its last scans may still say that the sample is within it.

Each scan on the reference's grid estimates the final error (``bound``: y_i = e_i + Δ_i); a
scan's noise near the tolerance (the ant's roll: 0.04-0.08° a scan against 0.05°, the
standing core's tilt) lets two in a row within it be a coin's toss, while their mean has a
fraction of one scan's noise. ``pooled_words`` gives ``converged`` where all of these hold,
else the verdict stays what ``settle.end_verdict`` says:

- the method's scans are independent enough for a mean (``POOLED_METHODS``: ``pca+icp``,
  whose per-scan variance is calibrated, ``trace_bound.SCATTER_PRIOR``; not ``pca``, whose frames
  move with the pose and repeat an error at one pose that no mean removes);
- at least ``settle.MIN_SCANS`` scans, not still changing (a drift or a jump: no floor);
- the mean itself within the tolerance in each part (the error norm the verdict asks for,
  from the best estimate the scans give of it);
- and its own whole 95 % bound vouching for it (``settle.vouches`` as for a changed
  sample: within ``CONVERGED_BOUND_TOLERANCES`` of the tolerance), the reference's shared
  draw (which no mean of scans removes), the speckle fixed to the material and the method's
  unseen bias in it: scans at about one pose share their speckle, so their scatter alone would
  understate the mean's error (the bound's variance is pooled with the calibrated k²σ² and
  carries the reference's share whole).

The pose the job ends at is the one the scans were taken about; no step is needed.
"""

from __future__ import annotations

from server.servo.bound import EndBound
from server.servo.settle import CONVERGED_BOUND_TOLERANCES, MIN_SCANS, vouches

__all__ = ["POOLED_METHODS", "pooled_words"]

#: Methods whose still scans' mean may earn ``converged`` (see the module).
POOLED_METHODS: frozenset[str] = frozenset({"pca+icp"})


def pooled_words(
    bound: EndBound | None,
    *,
    tol: tuple[float, float],
    method: str,
    why: str,
    changed: bool = False,
) -> str | None:
    """The reason of a ``converged`` end for a ``stalled`` fast verification (``why``: its
    words) whose last scans' mean earns it (see the module); None: it does not."""
    if method not in POOLED_METHODS or bound is None or bound.n_scans < MIN_SCANS:
        return None
    if bound.changing is not None or bound.t_mm > tol[0] or bound.r_deg > tol[1]:
        return None
    # A mean takes off the scans' own noise, not the reference's draw they all share: its
    # whole bound vouches, that draw in it (artefact soak seed 1, test 13, an ant: ±0.14°
    # judged less the draw vouched a mean truly 0.164° off; the whole ±0.165° did not).
    if not vouches(bound, tol=tol, changed=True):
        return None
    return (
        f"the mean of the last {bound.n_scans} scans on the reference's grid within "
        f"{1000 * tol[0]:g} µm and {tol[1]:g}° ({1000 * bound.t_mm:.1f} µm, "
        f"{bound.r_deg:.3f}°; its 95 % bound ±{1000 * bound.bound_t_mm:.0f} µm and "
        f"±{bound.bound_r_deg:.2f}°, within {CONVERGED_BOUND_TOLERANCES:g}x the tolerance), "
        f"though the scans one by one did not earn it ({why})"
    )
