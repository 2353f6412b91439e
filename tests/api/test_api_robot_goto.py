"""An operator drives the robot back to a stored biopsy's axes (``POST
/robot/go-to-biopsy/{id}``: operator only, refused in words while faulted or outside the
workspace), and a reference acquired near a travel limit answers with a warning in words
that says how much room is left for repositioning and what to do (issue 10, point 7)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from kits.api_testkit import (
    REFERENCE_POSE,
    assert_problem,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)


def test_go_to_a_biopsys_robot_pose(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        biopsy = api.get(f"/api/v1/biopsies/{ids['biopsy']}", role="viewer").json()
        assert biopsy["workspace_warning"] is None  # taken with room on every axis
        hexapod = api.ctx.rig.hexapod
        hexapod.move_absolute([1.0, -0.5, 0.3, 0.5, -0.5, 4.0])  # moved away since
        path = f"/api/v1/robot/go-to-biopsy/{ids['biopsy']}"

        assert_problem(api.post(path, role="lims"), 403)
        r = api.post(path, role="operator")
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["q"], biopsy["robot_q"], atol=1e-3)
        np.testing.assert_allclose(hexapod.q(), biopsy["robot_q"], atol=1e-3)
        audit = api.get("/api/v1/audit", params={"target": "rig/0"}).json()["items"]
        assert audit[0]["action"] == "robot.go-to-biopsy"
        assert audit[0]["detail"]["from"][5] == pytest.approx(4.0)

        assert_problem(api.post("/api/v1/robot/go-to-biopsy/999", role="operator"), 404)

        # A stored pose this rig cannot reach (its X range now starts at 0.5 mm, the biopsy
        # was taken at X = 0): refused in words, the robot stays.
        hexapod.move_absolute([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        limits = hexapod.limits
        hexapod._limits = dataclasses.replace(limits, q_min=(0.5, *limits.q_min[1:]))
        before = hexapod.q().copy()
        problem = assert_problem(api.post(path, role="operator"), 422)
        assert "outside" in problem["detail"] and "home the robot" in problem["detail"]
        np.testing.assert_array_equal(hexapod.q(), before)

        hexapod._limits = limits
        hexapod.stop()  # faulted: nothing moves until the fault is cleared
        problem = assert_problem(api.post(path, role="operator"), 409)
        assert "clear the fault" in problem["detail"]


def test_a_biopsy_of_another_rig_is_repositioned_to_not_driven_to(tmp_path: Path) -> None:
    """Its axes are another hexapod's about another base: refused in words, nothing moves."""
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        api.ctx.rig.rig_id = "rig-b"  # the same store, served by another rig now
        before = api.ctx.rig.hexapod.q().copy()
        r = api.post(f"/api/v1/robot/go-to-biopsy/{ids['biopsy']}", role="operator")
        problem = assert_problem(r, 409)
        assert "taken on rig 'sim'" in problem["detail"] and "reposition" in problem["detail"]
        np.testing.assert_array_equal(api.ctx.rig.hexapod.q(), before)


def test_a_reference_near_a_limit_warns_with_the_room_left(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        api.ctx.rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 28.5])  # 1.5° from 30°
        place(api, REFERENCE_POSE)
        r = api.post(f"/api/v1/samples/{ids['sample']}/biopsies", role="operator")
        assert r.status_code == 201, r.text
        warning = r.json()["workspace_warning"]
        assert warning is not None
        assert "W = 28.50° is 1.50° from its limit 30°" in warning
        assert "home the robot" in warning and "acquire the reference again" in warning
        for axis in ("X =", "Y =", "Z =", "U =", "V ="):  # only the axis near its limit
            assert axis not in warning
        # The warning belongs to the acquisition's answer; the record keeps the axes.
        stored = api.get(r.headers["Location"], role="viewer").json()
        assert stored["workspace_warning"] is None
        assert stored["robot_q"][5] == pytest.approx(28.5, abs=1e-3)
