"""The estimate gate along a weakly told DoF (issue 24: the domain run's ant 115, whose roll
the half grid tells to σ ≈ 0.95° from its first views, jumped 4° between estimates where the
gate allowed ~1.2°, and failed on "the segmentation is unreliable"): a jump along what the
estimates' own covariance says they cannot tell is allowed by it, and a give-up along it
blames the shape's weak DoF, not the segmentation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from server.geometry.transforms import make_T
from server.servo.safety import EstimateGate

ROLL_AXIS = np.array([1.0, 0.0, 0.0])  # the ant's long axis, say


def _cov(roll_std_deg: float) -> np.ndarray:
    """(6, 6) mm, deg: 1 µm and 0.02° per axis, ``roll_std_deg`` about ``ROLL_AXIS``."""
    C = np.diag([1e-6] * 3 + [0.02**2] * 3)
    C[3:, 3:] += (roll_std_deg**2 - 0.02**2) * np.outer(ROLL_AXIS, ROLL_AXIS)
    return C


def _rolled(deg: float, axis: np.ndarray = ROLL_AXIS) -> np.ndarray:
    return make_T(Rotation.from_rotvec(np.deg2rad(deg) * axis).as_matrix(), [4.0, 4.5, 1.0])


def _gate(cov: np.ndarray | None) -> EstimateGate:
    gate = EstimateGate()
    gate.predict(_rolled(0.0), centroid_step_mm=np.zeros(3), rotation_step_rad=np.zeros(3), cov=cov)
    return gate


def test_a_jump_along_a_weakly_told_roll_is_what_its_estimates_say() -> None:
    weak = _cov(0.95)
    assert _gate(weak).judge(_rolled(4.0), cov=weak).accepted
    # the same jump without the covariance, or about an axis the estimates tell well, is not
    assert not _gate(None).judge(_rolled(4.0)).accepted
    across = _gate(weak).judge(_rolled(4.0, np.array([0.0, 1.0, 0.0])), cov=weak)
    assert not across.accepted and across.own_deg < 0.05
    # a well told estimate's covariance changes nothing
    assert not _gate(_cov(0.02)).judge(_rolled(2.0), cov=_cov(0.02)).accepted


def test_a_give_up_along_a_weak_roll_blames_the_shape_not_the_segmentation() -> None:
    weak = _cov(0.95)
    gate = _gate(weak)
    verdicts = [gate.judge(_rolled(d), cov=weak) for d in (12.0, -12.0, 24.0)]
    assert verdicts[-1].give_up
    words = verdicts[-1].words(3)
    assert "tells only weakly" in words and "segmentation" not in words
    plain = _gate(None)
    verdicts = [plain.judge(_rolled(d)) for d in (12.0, -12.0, 24.0)]
    assert verdicts[-1].give_up and "segmentation is unreliable" in verdicts[-1].words(3)


def test_a_give_up_on_a_scan_that_finds_little_of_its_reference_doubts_the_sample() -> None:
    # An outside tester's case: the fly's reference with an ant put back, its estimates
    # scattering 3.2° along a weak rotation, the last finding 28 % of the reference's surface
    # again, was told to "take the reference on a finer grid".
    weak = _cov(0.95)
    gate = _gate(weak)
    verdicts = [gate.judge(_rolled(d), cov=weak) for d in (12.0, -12.0, 24.0)]
    words = verdicts[-1].words(3, matched=0.28)
    assert "tells only weakly" in words and "28 % of the reference's surface" in words
    assert "another one" in words and "finer grid" not in words
    # most of it found again: the weak DoF's own remedy
    assert "finer grid" in verdicts[-1].words(3, matched=0.85)
