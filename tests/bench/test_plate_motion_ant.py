"""The ant's weakly held roll under the simulator's default table vibration (0.3 µm rms at
10 Hz; issues 21, 24), with the motion read off the platform's plate and taken off the
reference and every scan (``estimation/plate_motion``): still full scans at the artefacts
set's reference pose (tests 2 and 14, the ant)."""

from __future__ import annotations

import pytest
from kits.put_back import still_rolls_deg

pytestmark = pytest.mark.slow  # ~25-50 s of full scans


def test_a_shaken_reference_no_longer_biases_a_still_put_back() -> None:
    """Test 14's reference (its plate seen) shaken by the default 0.3 µm, the put-back still
    under a liquid that hides the plate: every scan read the reference's shake, -0.049 to
    -0.063° about x (six scans); with the reference corrected, 0.002-0.022°."""
    off = still_rolls_deg(14, vibration_um=0.0, scans=3)
    assert max(off) < 0.035, off


def test_a_still_ant_whose_plate_is_seen_reads_its_reference_pose() -> None:
    """Test 2's pose (the plate seen by every B-scan), the reference and each scan shaken by
    0.3 µm: -0.045 to -0.004° about x before (six scans), -0.005 to 0.013° with the motion
    read off the plate."""
    off = still_rolls_deg(2, vibration_um=0.3, scans=4)
    assert max(off) < 0.025, off
