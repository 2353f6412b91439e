"""``/viewer/``: the viser scene through the app's reverse proxy, behind the token check.
Its HTTP GETs come back byte for byte (gzip, ETag and a Content-Security-Policy on top); its
WebSocket carries frames both ways; without a valid token (bearer or the console's cookie),
or from another site's page, both refuse."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import viser
from fastapi.testclient import TestClient
from kits.api_testkit import assert_problem, issue_tokens, make_settings
from kits.console_testkit import console_app
from starlette.websockets import WebSocketDisconnect

from server.api.auth import COOKIE_NAME
from server.api.viewer_proxy import WS_POLICY_VIOLATION

VISER_PAGE = Path(viser.__file__).parent / "client" / "build" / "index.html"
PROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def proxied(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, dict]]:
    settings = make_settings(tmp_path_factory.mktemp("viewer"), viser_port=0)
    tokens = issue_tokens(settings)
    with TestClient(console_app(settings)) as client:
        yield client, tokens


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_viewer_page_needs_a_token(proxied: tuple[TestClient, dict]) -> None:
    client, tokens = proxied
    client.cookies.clear()
    for path in ("/viewer/", "/viewer", "/viewer/index.html"):
        assert_problem(client.get(path, follow_redirects=False), 401)
        assert_problem(client.get(path, headers=bearer("not-a-token")), 401)
    r = client.get("/viewer", headers=bearer(tokens["viewer"]), follow_redirects=False)
    assert r.status_code == 307
    assert r.headers["location"] == "/viewer/"


def test_viewer_page_is_visers_own(proxied: tuple[TestClient, dict]) -> None:
    client, tokens = proxied
    client.cookies.clear()
    r = client.get("/viewer/", headers=bearer(tokens["viewer"]) | {"Accept-Encoding": "identity"})
    assert r.status_code == 200, r.text
    assert r.content == VISER_PAGE.read_bytes()
    assert r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "connect-src 'self'" in csp
    assert "frame-ancestors 'self'" in csp
    # The console's cookie admits it too (an iframe sends no Authorization header).
    client.cookies.set(COOKIE_NAME, tokens["viewer"])
    r2 = client.get("/viewer/?initialCameraUp=0,0,-1", headers={"Accept-Encoding": "gzip"})
    client.cookies.clear()
    assert r2.status_code == 200
    # Viser's gzip passes through untouched (httpx decodes it for us here).
    assert r2.headers["content-encoding"] == "gzip"
    assert r2.content == VISER_PAGE.read_bytes()
    etag = r2.headers["etag"]
    r3 = client.get(
        "/viewer/",
        headers=bearer(tokens["viewer"]) | {"If-None-Match": etag, "Accept-Encoding": "gzip"},
    )
    assert r3.status_code == 304
    # Viser's own 404 for what it does not have, and no escape from its folder.
    assert (
        client.get("/viewer/no-such-file.js", headers=bearer(tokens["viewer"])).status_code == 404
    )
    r4 = client.get("/viewer/%2e%2e/%2e%2e/etc/passwd", headers=bearer(tokens["viewer"]))
    assert r4.status_code == 404


def _refused(client: TestClient, path: str, headers: dict[str, str]) -> int:
    with (
        pytest.raises(WebSocketDisconnect) as exc,
        client.websocket_connect(path, subprotocols=[PROTOCOL], headers=headers),
    ):
        pass
    return exc.value.code


def test_viewer_websocket_needs_a_token(proxied: tuple[TestClient, dict]) -> None:
    client, tokens = proxied
    client.cookies.clear()
    assert _refused(client, "/viewer", {}) == WS_POLICY_VIOLATION
    assert _refused(client, "/viewer", bearer("not-a-token")) == WS_POLICY_VIOLATION
    assert _refused(client, "/viewer/", {"Cookie": f"{COOKIE_NAME}=wrong"}) == WS_POLICY_VIOLATION
    # A valid cookie sent from another site's page (cross-site WebSocket hijacking).
    foreign = {"Cookie": f"{COOKIE_NAME}={tokens['viewer']}", "Origin": "http://evil.example"}
    assert _refused(client, "/viewer", foreign) == WS_POLICY_VIOLATION


def test_viewer_websocket_carries_frames_both_ways(proxied: tuple[TestClient, dict]) -> None:
    client, tokens = proxied
    client.cookies.clear()
    server = client.app.state.ctx.scene.server  # type: ignore[attr-defined]
    before = set(server.get_clients())
    headers = {"Cookie": f"{COOKIE_NAME}={tokens['viewer']}", "Origin": "http://testserver"}
    with client.websocket_connect("/viewer", subprotocols=[PROTOCOL], headers=headers) as ws:
        assert ws.accepted_subprotocol == PROTOCOL
        # viser → browser: the scene's state (binary, msgpack).
        first = ws.receive_bytes()
        assert len(first) > 0
        # browser → viser: the camera the viewer reports shows up on the server.
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (1.0, 2.0, -30.0),
            "fov": 1.0,
            "near": 0.01,
            "far": 1000.0,
            "image_height": 480,
            "image_width": 640,
            "look_at": (4.0, 4.5, 1.7),
            "up_direction": (0.0, 0.0, -1.0),
        }
        ws.send_bytes(msgspec.msgpack.encode(camera))
        deadline = time.monotonic() + 10
        while True:
            new = [c for i, c in server.get_clients().items() if i not in before]
            try:
                if new and tuple(new[0].camera.position) == pytest.approx((1.0, 2.0, -30.0)):
                    break
            except Exception:  # viser has no camera for the client yet
                pass
            assert time.monotonic() < deadline, "the camera never reached viser"
            time.sleep(0.02)


def test_viewer_is_off_without_viser(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, viser_port=None)
    tokens = issue_tokens(settings)
    with TestClient(console_app(settings)) as client:
        assert_problem(client.get("/viewer/", headers=bearer(tokens["viewer"])), 503)
        assert_problem(client.get("/viewer/"), 401)
