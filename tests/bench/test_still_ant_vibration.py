"""The ant under in-scan vibration (issues 21, 24, 27): still scans at the artefacts set's
test 14 reference pose, under its 2 mm of liquid (the plate beyond the range), the motion
read off the liquid's surface (``estimation/cover_motion``) and taken off every scan."""

from __future__ import annotations

import pytest
from kits.put_back import still_rolls_deg


@pytest.mark.slow  # ~20-30 s of full scans
def test_a_still_ant_under_the_default_vibration_reads_its_reference_pose() -> None:
    """0.3 µm rms at 10 Hz (``motion.py``'s default). Full scans' B-scans see a cycle of the
    vibration every 0.38 mm, under the ant's 0.8 mm width: its roll about its long axis,
    weakly held by its rounded back, slid 0.11-0.12° in half the scans with nothing read
    (99494a2: 0.131, 0.008, 0.017, 0.119°); read off the liquid's surface: 0.006-0.013°."""
    off_deg = still_rolls_deg(14, vibration_um=0.3, scans=4)
    assert max(off_deg) < 0.06, off_deg


@pytest.mark.slow  # ~20-30 s of full scans
def test_a_still_ant_under_the_trials_own_vibration_reads_its_reference_pose() -> None:
    """The trial's own 1 µm rms: 0.167-0.275° off with nothing read (99494a2, four scans),
    0.010-0.052° read off the liquid's surface (0.004-0.026° without the lateral half of the
    vibration, which a flat face cannot see)."""
    off_deg = still_rolls_deg(14, vibration_um=1.0, scans=4)
    assert max(off_deg) < 0.09, off_deg
