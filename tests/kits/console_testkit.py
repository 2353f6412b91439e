"""Helpers of the console tests: the app on a real uvicorn server in a thread (loopback, a
free port, the quarter preset at ``ideal`` realism as ``api_testkit.make_settings`` pins it,
the viser scene on a free loopback port) and Debian's
headless Chromium driven by Playwright, with every request the page makes recorded."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
import uvicorn

from kits.api_testkit import issue_tokens, make_settings
from server.api.app import create_app

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # WebGL on the CPU for viser's canvas (no GPU here).
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
)
STARTUP_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclasses.dataclass
class LiveServer:
    url: str
    tokens: dict[str, str]
    app: Any

    @property
    def ctx(self) -> Any:
        return self.app.state.ctx

    def login_url(self, role: str) -> str:
        return f"{self.url}/?token={self.tokens[role]}"

    def client(self, role: str | None = "admin") -> httpx.Client:
        headers = {} if role is None else {"Authorization": f"Bearer {self.tokens[role]}"}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)


def console_app(settings: Any) -> Any:
    """The app as ``octservo serve`` builds it (``create_app`` installs the console)."""
    return create_app(settings)


@contextlib.contextmanager
def live_server(data_dir: Path, **overrides: Any) -> Iterator[LiveServer]:
    port = free_port()
    settings = make_settings(data_dir, **({"viser_port": 0, "port": port} | overrides))
    tokens = issue_tokens(settings)
    app = console_app(settings)
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield LiveServer(url=f"http://127.0.0.1:{port}", tokens=tokens, app=app)
    finally:
        server.should_exit = True
        thread.join(STARTUP_TIMEOUT_S)


def require_chromium() -> None:
    """Skip without Debian's chromium or Playwright, except in CI (``CI=true``): there the
    browser tests must run, so a missing browser fails them."""
    missing = []
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("the playwright Python package (pip install playwright)")
    if missing:
        why = "the console's browser tests need " + " and ".join(missing)
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(why)
        pytest.skip(why)


@dataclasses.dataclass
class Browser:
    """A Chromium page and what it did: the URLs it requested, its console errors."""

    page: Any
    context: Any
    requests: list[str]
    errors: list[str]

    def errors_but_the_3d_view_off(self) -> list[str]:
        """The page's errors less the 503 of /viewer/ on a server started without viser (the
        console shows "the 3D view is off" for it)."""
        off = ("/viewer/", "503 (Service Unavailable)")
        return [e for e in self.errors if not any(o in e for o in off)]

    def foreign_requests(self, base_url: str) -> list[str]:
        """Requests to any host but the app's own (data: and blob: URLs stay in the page)."""
        own = urlsplit(base_url).netloc
        return [
            u
            for u in self.requests
            if urlsplit(u).scheme not in ("data", "blob", "about") and urlsplit(u).netloc != own
        ]


@contextlib.contextmanager
def chromium(*, width: int = 1600, height: int = 1100) -> Iterator[Browser]:
    require_chromium()
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="octservo-chromium-")
    try:
        with sync_playwright() as p:
            context = p.chromium.launch_persistent_context(
                profile,
                executable_path=str(CHROMIUM),
                headless=True,
                args=list(CHROMIUM_ARGS),
                viewport={"width": width, "height": height},
            )
            requests: list[str] = []
            errors: list[str] = []
            context.on("request", lambda r: requests.append(r.url))
            context.on(
                "response",
                lambda r: (
                    errors.append(f"{r.status} {r.request.method} {r.url}")
                    if r.status >= 400
                    else None
                ),
            )
            page = context.pages[0] if context.pages else context.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.set_default_timeout(20_000)
            try:
                yield Browser(page=page, context=context, requests=requests, errors=errors)
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def choose_reference(
    page: Any, *, patient: str, biopsy_id: int, sample: str = "wing (insect)"
) -> None:
    """Pick a patient, its sample and a reference biopsy in the records panel (the console
    chooses nothing by itself)."""
    page.get_by_role("button", name=patient).click()
    page.get_by_role("heading", name=f"Samples of {patient}").wait_for()
    page.get_by_role("button", name=sample).click()
    page.get_by_label(f"reference {biopsy_id}").check()
    page.get_by_text(f"› reference biopsy {biopsy_id}.").wait_for()


def start_slow_job(server: LiveServer, biopsy_id: int) -> dict[str, Any]:
    """Put the sample back near the reference and start a repositioning slow enough
    (0.5 % of the rotation error per iteration) to be watched and stopped."""
    from kits.api_testkit import NEAR_POSE

    with server.client("operator") as c:
        place = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
        body = {
            "strategy": "paper",
            "control_step_s": 0.01,
            "max_iterations": 1000,
            "k_diverging": 100,
        }
        r = c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
        assert r.status_code == 202, r.text
        return r.json()  # type: ignore[no-any-return]


def run_job(server: LiveServer, biopsy_id: int, pose: tuple[float, ...], **body: Any) -> dict:
    """Put the sample back at ``pose`` (simulator), reposition to the biopsy with ``body``
    and wait (bounded) for the job's end; its row."""
    with server.client("operator") as c:
        place = {"translation_mm": list(pose[:3]), "rotation_deg": list(pose[3:])}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
        r = c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
        assert r.status_code == 202, r.text
        for _ in range(1200):
            job = c.get(f"/api/v1/jobs/{r.json()['id']}").json()
            if job["state"] not in ("queued", "running"):
                return job  # type: ignore[no-any-return]
            time.sleep(0.05)
    raise AssertionError("the job did not end")


def converged_job(
    server: LiveServer, biopsy_id: int, pose: tuple[float, ...], *, tries: int = 3, **body: Any
) -> dict:
    """``run_job`` until a job ends ``converged`` (the robot homed before each retry), for
    tests whose subject is how the console shows a converged job: a live server's jobs share
    the scanner's noise draws with whatever else acquired meanwhile, so under a loaded
    machine one may end ``settled`` (honestly: its bound beyond 3x the tolerance)."""
    ended = []
    for attempt in range(tries):
        if attempt:
            with server.client("operator") as c:
                assert c.post("/api/v1/robot/home").status_code == 200
        job = run_job(server, biopsy_id, pose, **body)
        if job["state"] == "converged":
            return job
        ended.append((job["state"], job["reason"]))
    raise AssertionError(f"no converged job in {tries} tries: {ended}")
