"""The ant under the default in-scan vibration (issues 21, 24, 27; ``motion_fit``): still
scans at the artefacts set's test 14 reference pose, its reference and each scan shaken by
0.3 µm rms at 10 Hz (``motion.py``'s default; the trial's own 1 µm would be harsher)."""

from __future__ import annotations

import pytest
from kits.put_back import still_rolls_deg


@pytest.mark.slow  # ~20-30 s of full scans
@pytest.mark.xfail(
    strict=True,
    reason="open (issues 21/24/27): the per-B-scan correction that fixes it (motion_fit under "
    "1 µm, every round) gave a FALSE converged verdict on the artefacts set's test 7",
)
def test_a_still_ant_under_the_default_vibration_reads_its_reference_pose() -> None:
    """Full scans' B-scans see a cycle of the vibration every 0.38 mm, under the ant's 0.8 mm
    width: its roll about its long axis, weakly held by its rounded back, slid 0.11-0.12° in
    half the scans (3-4x what a rigid fit of the true offsets gives) while the readings
    (0.17-0.5 µm rms) stayed under the correction's threshold (main: 0.131, 0.008, 0.017,
    0.119°). Taken off against the reference under 1 µm too, every round: 0.004-0.024°."""
    off_deg = still_rolls_deg(14, vibration_um=0.3, scans=4)
    assert max(off_deg) < 0.06, off_deg
