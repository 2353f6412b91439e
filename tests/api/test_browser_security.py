"""In-process checks of the browser-facing guards: the same-origin rule for cookie writes,
the security headers, the login link's confirmation, label validation, JSON nesting, and
the guard in front of viser's port (which a viser upgrade could silently bypass)."""

from __future__ import annotations

import http.client
from collections.abc import Iterator
from typing import Any

import pytest
from kits.api_testkit import Api, assert_problem, make_settings, running_app
from pydantic import ValidationError

from server.api import schemas
from server.api.auth import COOKIE_NAME
from server.api.browser import cross_origin_reason, own_origin
from server.api.middleware import json_depth
from server.services import viser_guard
from server.services.scene import LiveScene

OWN = "http://testserver"


def scope(headers: dict[str, str], *, scheme: str = "http") -> dict[str, Any]:
    raw = [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    return {"type": "http", "scheme": scheme, "headers": raw}


@pytest.mark.parametrize(
    ("headers", "allowed"),
    [
        ({"Host": "h:8000", "Origin": "http://h:8000"}, True),
        ({"Host": "h", "Origin": "http://h:80"}, True),  # the default port spelt out
        ({"Host": "h:8000", "Sec-Fetch-Site": "same-origin"}, True),
        ({"Host": "h:8000", "Sec-Fetch-Site": "same-origin", "Origin": "null"}, True),
        ({"Host": "h:8000", "Sec-Fetch-Site": "same-site", "Origin": "http://h:9000"}, False),
        ({"Host": "h:8000", "Sec-Fetch-Site": "cross-site"}, False),
        ({"Host": "h:8000", "Sec-Fetch-Site": "none"}, False),
        ({"Host": "h:8000", "Origin": "http://evil.example"}, False),
        ({"Host": "h:8000", "Origin": "http://h:9000"}, False),  # another port: same site
        ({"Host": "h:8000", "Origin": "https://h:8000"}, False),  # another scheme
        ({"Host": "h:8000", "Origin": "http://h:8000.evil.example"}, False),
        ({"Host": "h:8000", "Origin": "null"}, False),
        ({"Host": "h:8000"}, False),
    ],
)
def test_the_same_origin_rule(headers: dict[str, str], allowed: bool) -> None:
    reason = cross_origin_reason(scope(headers))
    assert (reason is None) is allowed, reason


def test_own_origin_follows_the_scheme_and_host() -> None:
    assert own_origin(scope({"Host": "lab.example"}, scheme="https")) == "https://lab.example:443"
    assert own_origin(scope({"Host": "127.0.0.1:8000"}, scheme="ws")) == "http://127.0.0.1:8000"
    assert own_origin(scope({})) is None


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("websec"))) as api:
        yield api


def test_cookie_writes_need_the_apps_own_origin(api: Api) -> None:
    client = api.client
    client.cookies.clear()
    client.cookies.set(COOKIE_NAME, api.tokens["operator"])
    try:
        for headers in ({}, {"Origin": "http://evil.example"}, {"Sec-Fetch-Site": "same-site"}):
            problem = assert_problem(client.post("/api/v1/robot/stop", headers=headers), 403)
            assert problem["type"].endswith(":cross-origin")
            assert "Authorization: Bearer" in problem["detail"]
        assert api.ctx.rig.hexapod.fault is None  # nothing reached the robot
        r = client.post("/api/v1/robot/stop", headers={"Origin": OWN})
        assert r.status_code == 200, r.text
        r = client.post("/api/v1/robot/clear-fault", headers={"Sec-Fetch-Site": "same-origin"})
        assert r.status_code < 300, r.text
        assert client.get("/api/v1/devices").status_code == 200  # reads are not affected
    finally:
        client.cookies.clear()
    # A bearer token is not a cookie: another origin's header changes nothing.
    r = api.post("/api/v1/robot/clear-fault", role="operator", headers={"Origin": "http://x.y"})
    assert r.status_code < 300, r.text


def test_every_answer_carries_the_security_headers(api: Api) -> None:
    for path in ("/", "/api/v1/health", "/api/v1/no-such", "/console/js/main.js", "/docs"):
        h = api.get(path, role=None).headers
        assert "frame-ancestors 'none'" in h["content-security-policy"], path
        assert h["x-frame-options"] == "DENY"
        assert h["x-content-type-options"] == "nosniff"
        assert h["referrer-policy"] == "no-referrer"
        assert h["cross-origin-opener-policy"] == "same-origin"
        assert h["cross-origin-resource-policy"] == "same-origin"
    assert "script-src 'self';" in api.get("/", role=None).headers["content-security-policy"]
    # The docs page's one inline script is admitted by its hash, nothing else inline.
    docs_csp = api.get("/docs", role=None).headers["content-security-policy"]
    assert "'sha256-" in docs_csp
    assert "'unsafe-inline'" not in docs_csp.split("script-src", 1)[1].split(";", 1)[0]
    # The viewer is framed by the console: its answers (even a 401) allow this origin only.
    h = api.get("/viewer/", role=None).headers
    assert h["x-frame-options"] == "SAMEORIGIN"
    assert "frame-ancestors 'self'" in h["content-security-policy"]
    # viser's own policy, even on an answer without a body (a 304 updates the cached page's).
    assert "'unsafe-inline'" in h["content-security-policy"]


def test_the_login_link_asks_before_replacing_a_session(api: Api) -> None:
    client = api.client
    client.cookies.clear()
    viewer, operator = api.tokens["viewer"], api.tokens["operator"]
    r = client.get(f"/?token={operator}", follow_redirects=False)
    assert r.status_code == 303
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert "max-age" not in cookie and "expires" not in cookie  # a session cookie
    # Signed in as the operator, a link with the viewer's token only asks.
    client.cookies.set(COOKIE_NAME, operator)
    r = client.get(f"/?token={viewer}", follow_redirects=False)
    assert r.status_code == 200
    assert "set-cookie" not in r.headers
    assert "viewer-test" in r.text and "operator-test" in r.text
    assert '<form method="post" action="/login">' in r.text
    assert "<script" not in r.text
    assert r.headers["cache-control"] == "no-store"
    # Its form posts back to this origin only (with or without a cookie).
    for cookies in (True, False):
        if not cookies:
            client.cookies.clear()
        bad = client.post("/login", data={"token": viewer}, headers={"Origin": "http://e.x"})
        assert_problem(bad, 403)
    client.cookies.set(COOKIE_NAME, operator)
    r = client.post(
        "/login", data={"token": viewer}, headers={"Origin": OWN}, follow_redirects=False
    )
    assert r.status_code == 303
    assert f"{COOKIE_NAME}={viewer}" in r.headers["set-cookie"]
    client.cookies.clear()
    # The same token again, or no cookie at all: straight in. From another site: ask first.
    client.cookies.set(COOKIE_NAME, viewer)
    assert client.get(f"/?token={viewer}", follow_redirects=False).status_code == 303
    client.cookies.clear()
    cross = client.get(f"/?token={viewer}", headers={"Sec-Fetch-Site": "cross-site"})
    assert cross.status_code == 200 and "set-cookie" not in cross.headers
    assert_problem(client.post("/login", data={"token": "nope"}, headers={"Origin": OWN}), 401)


@pytest.mark.parametrize(
    "bad",
    ["a\x00b", "ab\n", "a\rb", "\x1b[31m", "a\x85b", "a\u202eb", "a\u200bb", "a\u2060b", "\ufeffa"],
)
def test_labels_refuse_invisible_characters(api: Api, bad: str) -> None:
    cases = [
        ("/api/v1/patients", {"external_id": bad}, "body.external_id"),
        ("/api/v1/tokens", {"name": bad, "role": "viewer"}, "body.name"),
    ]
    for path, body, field in cases:
        problem = assert_problem(api.post(path, json=body), 422)
        assert [e["field"] for e in problem["errors"]] == [field]
    with pytest.raises(ValidationError, match="label"):
        schemas.SampleCreate(label=bad, kind="tissue")
    with pytest.raises(ValidationError, match="kind"):
        schemas.SampleCreate(label="ok", kind=bad)


def test_patterns_are_anchored_at_both_ends() -> None:
    with pytest.raises(ValueError, match="both anchors"):
        schemas.label(max_length=3, pattern="[a-z]+")
    # Pydantic's Rust engine: '$' refuses a trailing newline (Python's re would accept it).
    with pytest.raises(ValidationError):
        schemas.PatientCreate(external_id="P-1\n")
    assert schemas.PatientCreate(external_id=" P-1 ").external_id == "P-1"


def test_json_depth_counts_only_structure() -> None:
    assert json_depth(b'{"a": 1}') == 1
    assert json_depth(b"[[1], [[2]]]") == 3
    assert json_depth(b'{"a": "[[[[[[[[", "b": "\\"[[["}') == 1
    assert json_depth(b"[" * 100_000) == 100_000
    assert json_depth(b"42") == 0


def test_deep_json_is_a_400_problem_never_a_500(api: Api) -> None:
    for body in (b"[" * 100_000, b"[" * 900 + b"]" * 900, b'{"a":' * 40 + b"1" + b"}" * 40):
        for extra in ({}, {"Idempotency-Key": "deep-1"}):
            headers = {"Content-Type": "application/json"} | extra
            r = api.post("/api/v1/patients", role="lims", content=body, headers=headers)
            problem = assert_problem(r, 400)
            assert problem["type"].endswith(":json-too-deep")
    # Nested as deep as allowed: an ordinary 422 naming the field.
    r = api.post("/api/v1/patients", role="lims", json={"external_id": [[[[1]]]]})
    assert_problem(r, 422)
    # A body the JSON parser cannot even decode (not UTF-8): a typed problem, not about:blank.
    r = api.post("/api/v1/patients", role="lims", content=b'{"\xff": 1}',
                 headers={"Content-Type": "application/json"})  # fmt: skip
    problem = assert_problem(r, 400)
    assert problem["type"] != "about:blank"


def test_viser_answers_only_the_proxy(tmp_path_factory: pytest.TempPathFactory) -> None:
    """If a viser upgrade stops calling websockets.asyncio.server.serve through its module
    attribute, the guard is not in front of it: LiveScene refuses to start (and this fails)."""
    scene = LiveScene(port=0, fov_mm=(8.0, 9.0, 3.5))
    try:
        conn = http.client.HTTPConnection("127.0.0.1", scene.port, timeout=5)
        conn.request("GET", "/")
        r = conn.getresponse()
        assert r.status == 403
        assert b"<html" not in r.read().lower()
        conn.request("GET", "/", headers=scene.upstream_headers)
        r = conn.getresponse()
        assert r.status == 200
        assert b"<html" in r.read().lower()
        conn.close()
    finally:
        scene.close()
    from viser.infra import _infra

    assert _infra.websockets.asyncio.server.serve is viser_guard._guarded_serve
    assert _infra.websockets.exceptions.ConnectionClosedOK  # the rest is the real module
