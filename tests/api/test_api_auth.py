"""Authentication and roles: every route refuses a missing or wrong token (401) and a role
too weak for it (403); tokens never reach the logs."""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import uvicorn
from kits.api_testkit import ROLES, Api, assert_problem, make_settings, running_app

from server.api.app import create_app

# SPEC §6's table (plus the admin and listing routes of this API): the lowest role of each
# route. A route the app has and this table lacks fails `test_every_route_is_in_the_table`.
REQUIRED: dict[tuple[str, str], str | None] = {
    ("GET", "/api/v1/health"): None,
    ("GET", "/healthz"): None,
    ("GET", "/readyz"): None,
    ("GET", "/api/v1/devices"): "viewer",
    ("POST", "/api/v1/patients"): "lims",
    ("GET", "/api/v1/patients"): "lims",
    ("GET", "/api/v1/patients/{patient_id}"): "lims",
    ("POST", "/api/v1/patients/{patient_id}/samples"): "lims",
    ("GET", "/api/v1/patients/{patient_id}/samples"): "lims",
    ("GET", "/api/v1/samples/{sample_id}"): "lims",
    ("GET", "/api/v1/samples/{sample_id}/segmentation"): "lims",
    ("POST", "/api/v1/samples/{sample_id}/biopsies"): "operator",
    ("GET", "/api/v1/samples/{sample_id}/biopsies"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/volume"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/segmentation"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/cloud.ply"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/slices"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison.ply"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison/map"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison/slices"): "viewer",
    ("DELETE", "/api/v1/biopsies/{biopsy_id}"): "admin",
    ("POST", "/api/v1/biopsies/{biopsy_id}/sites"): "operator",
    ("GET", "/api/v1/biopsies/{biopsy_id}/sites"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/sites/{site_id}"): "viewer",
    ("DELETE", "/api/v1/biopsies/{biopsy_id}/sites/{site_id}"): "operator",
    ("POST", "/api/v1/biopsies/{biopsy_id}/reposition"): "lims",
    ("GET", "/api/v1/jobs"): "viewer",
    ("GET", "/api/v1/jobs/{job_id}"): "viewer",
    ("GET", "/api/v1/jobs/{job_id}/trace"): "viewer",
    ("GET", "/api/v1/jobs/{job_id}/trace.csv"): "viewer",
    ("GET", "/api/v1/jobs/{job_id}/settings"): "viewer",
    ("GET", "/api/v1/jobs/{job_id}/events"): "viewer",
    ("POST", "/api/v1/jobs/{job_id}/stop"): "lims",
    ("POST", "/api/v1/robot/stop"): "operator",
    ("POST", "/api/v1/robot/clear-fault"): "operator",
    ("POST", "/api/v1/robot/home"): "operator",
    ("POST", "/api/v1/robot/jog"): "operator",
    ("POST", "/api/v1/robot/go-to-biopsy/{biopsy_id}"): "operator",
    ("PATCH", "/api/v1/samples/{sample_id}"): "lims",
    ("POST", "/api/v1/sim/placement"): "operator",
    ("POST", "/api/v1/sim/new-session"): "operator",
    ("POST", "/api/v1/sim/meshes"): "operator",
    ("GET", "/api/v1/sim/meshes"): "viewer",
    ("GET", "/api/v1/sim/meshes/{name}"): "viewer",
    ("POST", "/api/v1/tokens"): "admin",
    ("GET", "/api/v1/tokens"): "admin",
    ("GET", "/api/v1/tokens/{token_id}"): "admin",
    ("DELETE", "/api/v1/tokens/{token_id}"): "admin",
    ("GET", "/api/v1/audit"): "admin",
    ("POST", "/api/v1/admin/calibration"): "admin",
    ("GET", "/api/v1/admin/calibration"): "admin",
    ("GET", "/metrics"): "viewer",
    ("GET", "/api/v1/session"): "viewer",
    ("POST", "/api/v1/session"): "viewer",
    ("DELETE", "/api/v1/session"): None,
    ("GET", "/api/v1/biopsies/{biopsy_id}/grid"): "viewer",
    ("POST", "/api/v1/scene/followup"): "lims",
    ("GET", "/api/v1/scene/followup"): "viewer",
}
PROTECTED = sorted((k, v) for k, v in REQUIRED.items() if v is not None)


def _url(path: str) -> str:
    # Ids that do not exist: a request that passes authentication ends in a 404 or 422.
    return (
        path.replace("{name}", "no-such-mesh")
        .replace("{patient_id}", "999999")
        .replace("{sample_id}", "999999")
        .replace("{biopsy_id}", "999999")
        .replace("{job_id}", "999999")
        .replace("{token_id}", "999999")
    )


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with running_app(make_settings(tmp_path_factory.mktemp("auth"))) as api:
        yield api


def test_every_route_is_in_the_table() -> None:
    paths = create_app(make_settings(Path("unused"))).openapi()["paths"]
    routes = {(method.upper(), path) for path, ops in paths.items() for method in ops}
    assert routes == set(REQUIRED)


@pytest.mark.parametrize(
    ("route", "role"), PROTECTED, ids=lambda v: " ".join(v) if isinstance(v, tuple) else str(v)
)
def test_route_refuses_missing_wrong_and_weak_tokens(
    api: Api, route: tuple[str, str], role: str
) -> None:
    method, path = route
    url = _url(path)
    problem = assert_problem(api.request(method, url, role=None), 401)
    assert "token" in problem["detail"]
    r = api.client.request(method, url, headers={"Authorization": "Bearer not-a-token"})
    assert_problem(r, 401)
    assert r.headers["www-authenticate"].startswith("Bearer")
    rank = ROLES.index(role)
    if rank > 0:
        weaker = ROLES[rank - 1]
        problem = assert_problem(api.request(method, url, role=weaker), 403)
        assert role in problem["detail"]
    allowed = api.request(method, url, role=role)
    assert allowed.status_code not in (401, 403), allowed.text


def test_health_needs_no_token(api: Api) -> None:
    r = api.get("/api/v1/health", role=None)
    assert r.status_code == 200
    assert r.json()["status"] == "ok"


def test_admin_issues_lists_and_revokes_tokens(api: Api) -> None:
    r = api.post("/api/v1/tokens", role="admin", json={"name": "lims-robot", "role": "lims"})
    assert r.status_code == 201, r.text
    created = r.json()
    secret = created["token"]
    assert r.headers["location"] == f"/api/v1/tokens/{created['id']}"
    bearer = {"Authorization": f"Bearer {secret}"}
    assert api.client.get("/api/v1/patients", headers=bearer).status_code == 200
    assert_problem(api.client.post("/api/v1/robot/stop", headers=bearer), 403)
    listed = api.get("/api/v1/tokens", role="admin").json()["items"]
    assert created["id"] in [t["id"] for t in listed]
    assert secret not in str(listed)
    assert api.delete(f"/api/v1/tokens/{created['id']}", role="admin").status_code == 204
    assert_problem(api.client.get("/api/v1/patients", headers=bearer), 401)
    assert created["id"] not in [t["id"] for t in api.get("/api/v1/tokens").json()["items"]]
    audit = api.get(f"/api/v1/audit?target=token/{created['id']}", role="admin").json()["items"]
    assert [e["action"] for e in audit] == ["token.revoke", "token.create"]
    assert all(e["actor"].startswith("admin-test") for e in audit)


def test_login_url_sets_an_httponly_cookie(api: Api) -> None:
    token = api.tokens["viewer"]
    r = api.client.get(f"/?token={token}", follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == "/"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie
    assert "samesite=strict" in cookie.lower()
    client = api.client
    client.cookies.set("octservo_token", token)
    try:
        assert client.get("/api/v1/devices").status_code == 200
        assert_problem(client.post("/api/v1/robot/stop"), 403)
    finally:
        client.cookies.clear()
    assert_problem(api.client.get("/?token=wrong", follow_redirects=False), 401)


def test_tokens_never_appear_in_the_logs(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """A real uvicorn server (its access log prints query strings): a token sent in the
    login URL, a bearer header and a cookie shows up nowhere in the output."""
    settings = make_settings(tmp_path)
    from kits.api_testkit import issue_tokens

    tokens = issue_tokens(settings)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # The server's loggers only (the test's own HTTP client logs the URLs it requests).
    for name in ("uvicorn", "uvicorn.access", "uvicorn.error", "octservo"):
        caplog.set_level(logging.DEBUG, logger=name)
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="debug")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=10) as client:
            for _ in range(200):  # the server starts in a few hundred ms
                try:
                    client.get("/api/v1/health")
                    break
                except httpx.ConnectError:
                    threading.Event().wait(0.05)
            admin, viewer = tokens["admin"], tokens["viewer"]
            assert client.get(f"/?token={viewer}").status_code in (200, 303)
            assert client.get("/api/v1/devices", headers={"Authorization": f"Bearer {admin}"})
            assert client.get("/api/v1/devices", headers={"Cookie": f"octservo_token={viewer}"})
            client.get(f"/api/v1/jobs?token={admin}&limit=1")
            client.get("/api/v1/devices", headers={"Authorization": "Bearer wrong-secret-123"})
    finally:
        server.should_exit = True
        thread.join(10)
    out, err = capfd.readouterr()
    text = out + err + caplog.text
    assert "GET /?token=[redacted]" in text  # the access log ran, redacted
    for secret in (*tokens.values(), "wrong-secret-123"):
        assert secret not in text


def test_cli_bootstraps_the_admin_token_once_and_issues_tokens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.api.app import ADMIN_TOKEN_FILE, bootstrap_admin_token
    from server.cli import main
    from server.store import open_database
    from server.store import repository as repo

    settings = make_settings(tmp_path)
    secret = bootstrap_admin_token(settings)
    assert secret is not None
    path = tmp_path / ADMIN_TOKEN_FILE
    assert path.read_text().strip() == secret
    assert path.stat().st_mode & 0o777 == 0o600
    assert bootstrap_admin_token(settings) is None  # printed once only
    assert main(["token", "create", "--role", "lims", "--name", "lims-robot",
                 "--data-dir", str(tmp_path)]) == 0  # fmt: skip
    issued = capsys.readouterr().out.strip()
    with open_database(tmp_path) as db, db.session() as s:
        admin, lims = repo.lookup_token(s, secret), repo.lookup_token(s, issued)
        assert admin is not None
        assert admin.role == "admin"
        assert lims is not None
        assert (lims.name, lims.role) == ("lims-robot", "lims")


@pytest.mark.parametrize("given_by", ["flag", "environment"])
def test_cli_token_goes_to_the_database_serve_uses(
    tmp_path: Path,
    database_url: str | None,
    given_by: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``token create --database-url`` (or ``OCTSERVO_DATABASE_URL``) issues the token where
    ``serve`` with the same setting reads it: a lab's shared database, not the data dir's
    SQLite (a SQLite URL outside the data dir stands for it on the sqlite backend)."""
    from server.cli import _serve_settings, build_parser, main
    from server.store.db import DB_FILENAME

    url = database_url or f"sqlite:///{(tmp_path / 'lab.db').as_posix()}"
    data_dir = tmp_path / "rig"
    flag = ["--database-url", url] if given_by == "flag" else []
    monkeypatch.delenv("OCTSERVO_DATABASE_URL", raising=False)
    if given_by == "environment":
        monkeypatch.setenv("OCTSERVO_DATABASE_URL", url)
    argv = ["token", "create", "--role", "operator", "--data-dir", str(data_dir), *flag]
    assert main(argv) == 0
    secret = capsys.readouterr().out.strip()
    assert not (data_dir / DB_FILENAME).exists()  # nothing went to a local SQLite
    settings, why = _serve_settings(
        build_parser().parse_args(["serve", "--data-dir", str(data_dir), *flag])
    )
    assert settings is not None, why
    assert settings.database_url == url
    server_settings = make_settings(data_dir, database_url=settings.database_url)
    with running_app(server_settings, tokens={"operator": secret}) as api:
        r = api.get("/api/v1/session", role="operator")
        assert r.status_code == 200, r.text
        assert r.json()["role"] == "operator"


def test_cli_token_says_why_when_the_database_does_not_answer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import main

    port = _free_port()  # nothing listens there
    url = f"postgresql+psycopg://octservo:secret-pw@127.0.0.1:{port}/octservo"
    argv = ["token", "create", "--role", "lims", "--data-dir", str(tmp_path), "--database-url", url]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # no secret printed
    assert "does not answer" in captured.err and "secret-pw" not in captured.err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
