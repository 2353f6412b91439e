"""The console's own routes and files: the session (who am I, cookie login and logout), a
biopsy's grid, the follow-up cloud in the 3D scene; the console's files under /console/.
Without a token, the console's data, the API and /viewer/ all refuse."""

from __future__ import annotations

import io
from collections.abc import Iterator
from http.cookies import SimpleCookie

import numpy as np
import pytest
from fastapi.testclient import TestClient
from kits.api_testkit import (
    NEAR_POSE,
    ROLES,
    Api,
    assert_problem,
    follow_events,
    issue_tokens,
    make_settings,
    place,
    register_and_acquire,
)
from kits.console_testkit import console_app
from PIL import Image

from server.api.auth import COOKIE_NAME
from server.api.routers.console import FOLLOWUP_NODE
from server.devices.presets import get_preset

#: The console's routes and the lowest role of each (None: no token needed).
CONSOLE_ROUTES: dict[tuple[str, str], str | None] = {
    ("GET", "/api/v1/session"): "viewer",
    ("POST", "/api/v1/session"): "viewer",
    ("DELETE", "/api/v1/session"): None,
    ("GET", "/api/v1/biopsies/{biopsy_id}/grid"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison/slices"): "viewer",
    ("GET", "/api/v1/biopsies/{biopsy_id}/comparison/map"): "viewer",
    ("POST", "/api/v1/scene/followup"): "lims",
    ("GET", "/api/v1/scene/followup"): "viewer",
}


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """An app with the console and the viser scene, one repositioning done."""
    settings = make_settings(tmp_path_factory.mktemp("console-api"), viser_port=0)
    tokens = issue_tokens(settings)
    with TestClient(console_app(settings)) as client:
        api = Api(client=client, tokens=tokens)
        ids = register_and_acquire(api, external_id="PAT-CONSOLE")
        place(api, NEAR_POSE)
        job = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json={})
        assert job.status_code == 202, job.text
        events = follow_events(api, job.json()["id"])
        api.ids = ids | {"followup": events[-1]["data"]["followup_biopsy_id"]}  # type: ignore[attr-defined]
        api.ids["job"] = job.json()["id"]  # type: ignore[attr-defined]
        api.events = events  # type: ignore[attr-defined]
        yield api


def test_the_console_routes_are_documented(api: Api) -> None:
    paths = api.client.get("/openapi.json").json()["paths"]
    documented = {(m.upper(), p) for p, ops in paths.items() for m in ops}
    assert set(CONSOLE_ROUTES) <= documented
    assert not any(p.startswith("/viewer") for p in paths)  # the proxy is not API


@pytest.mark.parametrize(
    ("route", "role"),
    sorted((k, v) for k, v in CONSOLE_ROUTES.items() if v is not None),
    ids=lambda v: " ".join(v) if isinstance(v, tuple) else str(v),
)
def test_console_routes_refuse_missing_wrong_and_weak_tokens(
    api: Api, route: tuple[str, str], role: str
) -> None:
    method, path = route
    which = "followup" if "/comparison/" in path else "biopsy"  # a reference answers 409
    url = path.replace("{biopsy_id}", str(api.ids[which]))  # type: ignore[attr-defined]
    body = {"json": {"biopsy_id": None}} if method == "POST" and "scene" in path else {}
    api.client.cookies.clear()
    assert_problem(api.request(method, url, role=None, **body), 401)
    r = api.client.request(method, url, headers={"Authorization": "Bearer nope"}, **body)
    assert_problem(r, 401)
    rank = ROLES.index(role)
    if rank > 0:
        assert_problem(api.request(method, url, role=ROLES[rank - 1], **body), 403)
    assert api.request(method, url, role=role, **body).status_code < 400


def test_session_says_who_and_logs_the_browser_in_and_out(api: Api) -> None:
    client = api.client
    client.cookies.clear()
    for role in ROLES:
        me = api.get("/api/v1/session", role=role).json()
        assert me["role"] == role
        assert me["name"] == f"{role}-test"
        assert api.tokens[role] not in str(me)
    r = api.post("/api/v1/session", role="operator")
    assert r.status_code == 204
    cookie = SimpleCookie(r.headers["set-cookie"])[COOKIE_NAME]
    assert cookie.value == api.tokens["operator"]
    assert cookie["httponly"] is True
    assert cookie["samesite"].lower() == "strict"
    assert not cookie["max-age"] and not cookie["expires"]  # a session cookie
    assert r.headers["cache-control"] == "no-store"
    # The cookie alone now speaks for the browser: the API, the console's data, the viewer.
    client.cookies.set(COOKIE_NAME, api.tokens["operator"])
    assert client.get("/api/v1/session").json()["role"] == "operator"
    assert client.get("/api/v1/devices").status_code == 200
    assert client.get("/viewer/").status_code == 200
    # A cookie-only DELETE must come from the console's own page (as a browser says it does).
    assert_problem(client.delete("/api/v1/session"), 403)
    r = client.delete("/api/v1/session", headers={"Origin": "http://testserver"})
    assert r.status_code == 204
    assert 'octservo_token=""' in r.headers["set-cookie"] or "Max-Age=0" in r.headers["set-cookie"]
    client.cookies.clear()
    assert_problem(client.get("/api/v1/session"), 401)
    assert_problem(api.post("/api/v1/session", role=None), 401)


def test_without_a_token_the_console_api_and_viewer_refuse(api: Api) -> None:
    client = api.client
    client.cookies.clear()
    # The page itself is only a login form: everything it would show needs a token.
    page = client.get("/")
    assert page.status_code == 200
    assert "Content-Security-Policy" in page.text
    for path in (
        "/api/v1/session",
        "/api/v1/devices",
        "/api/v1/patients",
        "/api/v1/jobs",
        f"/api/v1/biopsies/{api.ids['biopsy']}/slices",  # type: ignore[attr-defined]
        "/viewer/",
    ):
        assert_problem(client.get(path), 401)
    assert_problem(client.get("/?token=not-a-token", follow_redirects=False), 401)


def test_console_files_are_served_by_the_app(api: Api) -> None:
    client = api.client
    for path in ("/console/js/main.js", "/console/console.css", "/console/js/charts.js"):
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["cache-control"] == "no-cache"
    assert (
        client.get("/console/js/main.js")
        .headers["content-type"]
        .startswith(("text/javascript", "application/javascript"))
    )
    assert client.get("/console/../server/api/app.py").status_code == 404
    assert client.get("/console/js/nothing.js").status_code == 404


def test_grid_gives_the_slice_ranges(api: Api) -> None:
    bid = api.ids["biopsy"]  # type: ignore[attr-defined]
    grid = api.get(f"/api/v1/biopsies/{bid}/grid", role="viewer").json()
    preset = get_preset("quarter")
    assert tuple(grid["shape"]) == preset.shape
    np.testing.assert_allclose(grid["voxel_size_um"], preset.voxel_size_um)
    np.testing.assert_allclose(grid["fov_mm"], preset.fov_mm)
    nx, ny, nz = grid["shape"]
    for axis, n in (("x", nx), ("y", ny), ("enface", nz)):
        ok = api.get(f"/api/v1/biopsies/{bid}/slices?axis={axis}&index={n - 1}", role="viewer")
        assert ok.status_code == 200
        assert_problem(
            api.get(f"/api/v1/biopsies/{bid}/slices?axis={axis}&index={n}", role="viewer"), 422
        )
    assert_problem(api.get("/api/v1/biopsies/999999/grid", role="viewer"), 404)
    # The counts' dB scale, as the simulated scanner recorded it, and what its 0 dB is.
    scale = grid["intensity"]
    assert scale["db_window"] == [-10.0, 60.0] and scale["max_count"] == 255
    assert scale["db_per_count"] == pytest.approx(70 / 255)
    assert "noise floor" in scale["zero_db"] and scale["noise_floor_db"] is not None


def test_comparison_images_on_the_references_pixels(api: Api) -> None:
    fu, ref = api.ids["followup"], api.ids["biopsy"]  # type: ignore[attr-defined]
    c = api.get(f"/api/v1/biopsies/{fu}/comparison", role="viewer").json()
    assert c["colour_scale_mm"] == pytest.approx(max(c["distances"]["p95_mm"], 0.020))
    for axis, index in (("y", 50), ("x", 10), ("enface", 120), ("surface", None)):
        q = f"axis={axis}" + ("" if index is None else f"&index={index}")
        ref_png = api.get(f"/api/v1/biopsies/{ref}/slices?{q}", role="viewer")
        size = Image.open(io.BytesIO(ref_png.content)).size
        for view in ("overlay", "difference", "followup"):
            r = api.get(f"/api/v1/biopsies/{fu}/comparison/slices?{q}&view={view}", role="viewer")
            assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
            assert Image.open(io.BytesIO(r.content)).size == size, (axis, view)
    overlay = np.asarray(
        Image.open(
            io.BytesIO(
                api.get(
                    f"/api/v1/biopsies/{fu}/comparison/slices?axis=surface", role="viewer"
                ).content
            )
        ).convert("RGB")
    )
    assert (overlay[..., 1] != overlay[..., 0]).any()  # green is the follow-up's, not a copy
    assert_problem(api.get(f"/api/v1/biopsies/{ref}/comparison/slices", role="viewer"), 409)
    assert_problem(
        api.get(f"/api/v1/biopsies/{fu}/comparison/slices?axis=enface&index=9999", role="viewer"),
        422,
    )
    assert_problem(api.get(f"/api/v1/biopsies/{fu}/comparison/slices?view=x", role="viewer"), 422)
    m = api.get(f"/api/v1/biopsies/{fu}/comparison/map", role="viewer")
    assert m.status_code == 200 and m.headers["content-type"] == "image/png"
    nx, ny, _ = get_preset("quarter").shape
    assert Image.open(io.BytesIO(m.content)).size == (nx, ny)  # x across, y down, 80 µm
    assert_problem(api.get(f"/api/v1/biopsies/{ref}/comparison/map", role="viewer"), 409)


def test_followup_cloud_in_the_scene_by_distance(api: Api) -> None:
    scene = api.ctx.scene
    fu, ref = api.ids["followup"], api.ids["biopsy"]  # type: ignore[attr-defined]
    assert_problem(api.post("/api/v1/scene/followup", role="lims", json={"biopsy_id": ref}), 409)
    assert_problem(api.post("/api/v1/scene/followup", role="lims", json={"biopsy_id": 999999}), 404)
    r = api.post("/api/v1/scene/followup", role="lims", json={"biopsy_id": fu})
    assert r.status_code == 204, r.text
    from server.api.routers.console import _followup_handles

    handle = _followup_handles[scene]
    assert handle.name == FOLLOWUP_NODE
    assert handle.visible
    colors = np.asarray(handle.colors)
    points = np.asarray(handle.points)
    assert colors.shape == points.shape and colors.dtype == np.uint8
    assert api.get("/api/v1/scene/followup", role="viewer").json() == {"biopsy_id": fu}
    n_points = api.get(f"/api/v1/biopsies/{fu}", role="viewer").json()["n_points"]
    assert len(points) == min(n_points, scene.max_points)
    # Back in place: nearly every point is unchanged, i.e. the dark end of viridis.
    assert np.median(colors[:, 2]) > np.median(colors[:, 1])
    r = api.post("/api/v1/scene/followup", role="lims", json={"biopsy_id": None})
    assert r.status_code == 204
    assert not handle.visible
    assert api.get("/api/v1/scene/followup", role="viewer").json() == {"biopsy_id": None}


def test_an_iterations_point_counts_are_a_biopsys(api: Api) -> None:
    """Trace, events and CSV: n_points the surface points kept (a biopsy's count, the cloud
    it would store), n_pca_points the PCA's share of them (a biopsy's quality.n_pca_points)."""
    job = api.ids["job"]  # type: ignore[attr-defined]
    rows = api.get(f"/api/v1/jobs/{job}/trace", role="viewer").json()["rows"]
    counts = [(r["n_points"], r["n_pca_points"]) for r in rows]
    assert counts and all(0 < pca <= kept for kept, pca in counts)
    assert any(pca < kept for kept, pca in counts)  # the detail kept for ICP adds points
    live = [e["data"] for e in api.events if e["event"] == "iteration"]  # type: ignore[attr-defined]
    assert [(d["n_points"], d["n_pca_points"]) for d in live] == counts
    csv = api.get(f"/api/v1/jobs/{job}/trace?format=csv", role="viewer").text.splitlines()
    head = csv[0].split(",")
    at = head.index("n_points"), head.index("n_pca_points")
    assert [tuple(int(line.split(",")[i]) for i in at) for line in csv[1:]] == counts


def test_the_db_scale_is_what_the_scanner_recorded_and_nothing_made_up() -> None:
    from server.api.routers.console import intensity_scale

    assert intensity_scale({}, max_count=255) is None  # no window recorded: no dB given
    assert intensity_scale({"db_window": [5.0, 5.0]}, max_count=255) is None
    thorlabs = intensity_scale({"db_window": [0.0, 70.0]}, max_count=65535)
    assert thorlabs is not None and thorlabs.db_per_count == pytest.approx(70 / 65535)
    assert "scanner's own dB scale" in thorlabs.zero_db and thorlabs.noise_floor_db is None
    sim = {"db_window": [-10, 60], "db_reference": "the noise floor", "noise_floor_db": 1.5}
    scale = intensity_scale(sim, max_count=255)
    assert scale is not None and (scale.zero_db, scale.noise_floor_db) == ("the noise floor", 1.5)
    # Replayed from a file: the file's window, and the device's 0 dB no longer claimed.
    replayed = intensity_scale(sim | {"source_format": "thorlabs-oct"}, max_count=255)
    assert replayed is not None and "file's own dB scale" in replayed.zero_db
    assert replayed.noise_floor_db is None
