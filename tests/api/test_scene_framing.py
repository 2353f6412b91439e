"""The 3D view frames its camera: on the field of view until a reference is shown, then on
the reference cloud (new viewers and "Reset View" alike, so ``/viewer/`` and the console's
panel show the clouds, not an empty corner)."""

from __future__ import annotations

import numpy as np
import pytest

from server.services.scene import LiveScene


def test_the_camera_looks_at_the_fov_then_at_the_reference_cloud() -> None:
    scene = LiveScene(port=0, fov_mm=(8.0, 9.0, 3.5))
    try:
        camera = scene.server.initial_camera
        np.testing.assert_allclose(camera.look_at, [4.0, 4.5, 1.75])
        assert camera.position[2] < 0  # above the sample: the oct frame's z points down
        rng = np.random.default_rng(0)
        cloud = rng.uniform([5.0, 5.0, 1.0], [6.0, 6.5, 1.2], size=(500, 3))
        scene.show_reference(cloud, np.eye(4))
        np.testing.assert_allclose(camera.look_at, cloud.mean(axis=0))
        distance = np.linalg.norm(camera.position - camera.look_at)
        assert 1.0 < distance < 5.0  # close enough that a 1.5 mm cloud fills the view
    finally:
        scene.close()


def test_viser_s_own_address_box_is_not_printed(capsys: pytest.CaptureFixture[str]) -> None:
    """viser prints "HTTP http://127.0.0.1:<port>" in a box; that port answers a browser 403
    (the console's /viewer/ proxy is the way in), so ``serve`` does not show it."""
    scene = LiveScene(port=0, fov_mm=(8.0, 9.0, 3.5))
    try:
        out = capsys.readouterr().out
        assert "Websocket" not in out and f":{scene.port}" not in out, out
    finally:
        scene.close()
