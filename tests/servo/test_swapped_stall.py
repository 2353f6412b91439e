"""A stall on a sample that reads changed doubts the sample before the tolerance (an outside
tester's case: the branch's reference with a fly put back stalled 63 µm and 1.3° off, truly
324 µm and 12.9°, reading 18 % of its reference unmatched and 12.5 µm rms deformed, and was
told "the pose estimate is too noisy for this tolerance …: start again with a larger
tolerance, or check the rig", nothing of the sample in doubt)."""

from __future__ import annotations

import pytest
from kits.near_trial import near_trial, run_near

from server.servo.convergence import remedy
from server.servo.ending import CHANGED_STALL_REMEDY

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_a_swapped_sample_that_stalls_is_not_told_to_loosen_the_tolerance() -> None:
    _, result = run_near(near_trial(sample="branch", repositioned_sample="fly"))
    reason = result.reason or ""
    assert result.state == "failed", reason
    assert remedy("stalled", method="pca+icp") not in reason, reason
    if "sample changed since its reference" in reason:  # a stall's end: the sample in doubt
        assert CHANGED_STALL_REMEDY in reason and "not this reference's" in reason, reason
    else:  # another end (a jump, a refusal) names the sample itself
        assert "this reference" in reason, reason
