"""No cover, no shift (issue 21's check firing falsely): the API bench's job (the fly on
the implicit simulated rig, its 1° / 0.2 mm hand-eye error, put back 1.5 mm and 8° off its
reference) failed after 14 scans, "the platform lies 56 µm deeper than at the reference …
no cover's face shows". The plate's RANSAC pick flipped between the tape and the plate,
and the gap to the predicted plate was read under the cloud, which moves with the sample
while the two plates lie 1.3° apart. Here the sample is put where the job took it, and the
platform must read where it read at the reference, to well within the threshold."""

from __future__ import annotations

import numpy as np
import pytest

from server.bench.api import OFFSET_POSE
from server.bench.soak import REFERENCE_POSE
from server.devices.sim.rig import SimulatedRig
from server.estimation.platform_shift import UNSEEN_LAYER_UM
from server.estimation.segmentation import SegmentationParams
from server.services.settings import DEFAULT_CALIBRATION_ERROR
from server.servo.observe import acquire
from server.servo.session import build_reference

#: Where the sample is scanned: along the bench's way back (shares of its offset), and
#: farther, 3.6 mm and 15° off (within the soak's draws), where the old reading was +77 µm.
OFFSETS = (
    *(np.multiply(share, OFFSET_POSE) for share in (1.0, 0.6, 0.3)),
    np.array([3.0, 2.0, 0.3, 2.0, -2.0, 15.0]),
)


@pytest.mark.parametrize("preset", ["half"])
def test_no_cover_reads_no_shift_along_the_way_back(preset: str) -> None:
    rig = SimulatedRig(
        preset=preset, sample="fly", seed=0, calibration_error=DEFAULT_CALIBRATION_ERROR
    )
    rig.place_sample_at_pose(REFERENCE_POSE)
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    reference = build_reference(
        scan.volume, method="pca+icp", params=SegmentationParams(), platform_plane_hint=scan.hint
    )
    assert reference.estimator.reference is not None
    assert reference.estimator.reference.platform_offset_um is not None
    shifts = []
    for offset in OFFSETS:
        rig.place_sample_at_pose(np.add(REFERENCE_POSE, offset))
        scan = acquire(
            scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration
        )
        estimate = reference.estimator.estimate(scan.volume, platform_plane_hint=scan.hint)
        shifts.append(estimate.quality.platform_shift_um)
    assert all(s is not None for s in shifts), shifts
    # Within a fifth of the threshold (here 0-1.5 µm): before, +7 to +77 µm.
    assert max(abs(s) for s in shifts) < UNSEEN_LAYER_UM / 5, shifts
