"""``pose_errors`` (issue 27: the uncertainty's Jacobian takes its 12 pose errors in one
scipy call) gives ``pose_error``'s numbers to the bit, from tiny turns to large ones."""

from __future__ import annotations

import numpy as np

from server.geometry.transforms import make_T, pose_error, pose_errors, rotation_from_theta_u


def test_the_batch_is_pose_error_one_by_one() -> None:
    rng = np.random.default_rng(3)
    T_ref = make_T(rotation_from_theta_u([0.1, -0.2, 0.3]), [4.0, 4.5, 1.0])
    Ts = [
        make_T(rotation_from_theta_u(rng.normal(0.0, s, 3)), rng.normal(0.0, 2.0, 3)) @ T_ref
        for s in (0.0, 1e-9, 1e-6, 1e-3, 0.1, 1.0, 3.0)
        for _ in range(4)
    ]
    one = np.array([pose_error(T_ref, T) for T in Ts])
    assert np.array_equal(pose_errors(T_ref, np.array(Ts)), one)
