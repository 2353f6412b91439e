"""The 3D view shows a cloud before this process's first acquisition (issue 12, point 5):
at start-up, the rig's newest reference biopsy from the store, with the camera framed on it;
with none stored, the field of view, until the first reference is acquired."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from kits.api_testkit import Api, issue_tokens, make_settings, register_and_acquire
from kits.console_testkit import console_app


def test_the_scene_starts_on_the_newest_reference_framed(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "d", viser_port=0)
    tokens = issue_tokens(settings)
    with TestClient(console_app(settings)) as client:
        scene = client.app.state.ctx.scene  # type: ignore[attr-defined]
        assert not scene._reference.visible  # an empty store: nothing to show yet
        np.testing.assert_allclose(
            scene.server.initial_camera.look_at, np.asarray(scene_fov(client)) / 2
        )
        api = Api(client=client, tokens=tokens)
        register_and_acquire(api, external_id="PAT-SCENE-1")
        newest = register_and_acquire(api, external_id="PAT-SCENE-2")["biopsy"]

    with TestClient(console_app(settings)) as client:  # a new process on the same store
        scene = client.app.state.ctx.scene  # type: ignore[attr-defined]
        api = Api(client=client, tokens=tokens)
        b = api.get(f"/api/v1/biopsies/{newest}", role="viewer").json()
        cloud = api.get(f"/api/v1/biopsies/{newest}/cloud.ply", role="viewer")
        assert cloud.status_code == 200
        assert scene._reference.visible and scene._reference_frame.visible
        shown = np.asarray(scene._reference.points)
        assert len(shown) == min(b["n_points"], scene.max_points)
        np.testing.assert_allclose(
            scene._reference_frame.position, np.asarray(b["T_oct_sample"])[:3, 3]
        )
        # The camera looks at that cloud (new viewers and "Reset View"), not the empty box.
        look_at = np.asarray(scene.server.initial_camera.look_at)
        assert np.linalg.norm(look_at - shown.mean(axis=0)) < 0.2


def scene_fov(client: TestClient) -> tuple[float, float, float]:
    return tuple(client.app.state.ctx.rig.preset.fov_mm)  # type: ignore[attr-defined]
