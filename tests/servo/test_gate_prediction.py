"""The gate's prediction, which the loop passes to the estimator as ICP's first start (issue 24:
after a whole step the last accepted estimate is ~1 mm from where the robot took the sample;
``tests/estimation/test_predicted_start.py``)."""

from __future__ import annotations

import numpy as np

from server.geometry.transforms import rotation_from_theta_u
from server.servo.safety import EstimateGate


def test_the_loop_passes_the_gates_prediction() -> None:
    """The prediction the loop passes is the gate's: the accepted estimate moved by the step
    (the centroid by the step, the body turned about it)."""
    gate = EstimateGate()
    assert gate.predicted is None
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    gate.predict(T, centroid_step_mm=[0.1, 0.0, 0.0], rotation_step_rad=[0.0, 0.0, 0.01])
    P = gate.predicted
    assert P is not None
    assert np.allclose(P[:3, 3], [1.1, 2.0, 0.5])
    assert np.allclose(P[:3, :3], rotation_from_theta_u(np.array([0.0, 0.0, 0.01])))
