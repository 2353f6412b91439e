"""Helpers of the API tests: an app on a quarter-preset simulated rig over a real SQLite file,
a token per role, the LIMS steps, and a Server-Sent Events reader.

The rig is at ``ideal`` realism, not ``serve``'s default ``rig``: these tests were tuned on the
ideal scanner at the quarter grid, where at ``rig`` the paper's strategy stalls above its
0.02° (0.07° measured). An empty repositioning body runs the API's default, the fast strategy
(5 µm / 0.05°); a test of the paper's asks for ``strategy: "paper"``. A test of the product's
default passes ``realism="rig"`` (test_serve_defaults.py)."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from server.api.app import create_app
from server.bench.live import parse_sse  # the benchmark's SSE reader serves the tests too
from server.services.settings import Settings
from server.store import open_database
from server.store import repository as repo

ROLES = ("viewer", "lims", "operator", "admin")
#: Where the reference is taken (table2.json's pose: t mm, θu deg) and a placement close to
#: it, so a repositioning takes ~30 iterations (~1 s) on the quarter preset.
REFERENCE_POSE = (4.0, 4.5, 1.0, 0.0, 0.0, 10.0)
NEAR_POSE = (4.3, 4.2, 1.1, 2.0, -1.0, 13.0)


def make_settings(data_dir: Path, **overrides: Any) -> Settings:
    kw: dict[str, Any] = {
        "preset": "quarter",
        "realism": "ideal",  # see the module docstring
        "viser_port": None,
        "seed": 0,
    } | overrides
    return Settings(data_dir=data_dir, **kw)


def issue_tokens(settings: Settings) -> dict[str, str]:
    """One token per role, issued in the store before the app starts."""
    with open_database(settings.data_dir, settings.database_url) as db, db.session() as s:
        return {role: repo.create_token(s, name=f"{role}-test", role=role) for role in ROLES}


@dataclasses.dataclass
class Api:
    """A started app and a client that speaks as a role: ``api.post(path, role="lims")``."""

    client: TestClient
    tokens: dict[str, str]

    @property
    def app(self) -> Any:
        return self.client.app

    @property
    def ctx(self) -> Any:
        return self.client.app.state.ctx  # type: ignore[attr-defined]

    def headers(self, role: str | None, extra: dict[str, str] | None = None) -> dict[str, str]:
        h = {} if role is None else {"Authorization": f"Bearer {self.tokens[role]}"}
        return h | (extra or {})

    def request(self, method: str, path: str, *, role: str | None = "admin", **kw: Any) -> Any:
        headers = self.headers(role, kw.pop("headers", None))
        # Only the bearer header authenticates here: a session cookie that an earlier answer
        # set (POST /api/v1/session, /?token=) must not leak into the next request.
        self.client.cookies.clear()
        return self.client.request(method, path, headers=headers, **kw)

    def get(self, path: str, **kw: Any) -> Any:
        return self.request("GET", path, **kw)

    def post(self, path: str, **kw: Any) -> Any:
        return self.request("POST", path, **kw)

    def delete(self, path: str, **kw: Any) -> Any:
        return self.request("DELETE", path, **kw)


@contextlib.contextmanager
def running_app(settings: Settings, tokens: dict[str, str] | None = None) -> Iterator[Api]:
    """The app with its lifespan running (a TestClient context)."""
    tokens = tokens if tokens is not None else issue_tokens(settings)
    with TestClient(create_app(settings)) as client:
        yield Api(client=client, tokens=tokens)


def place(api: Api, pose: tuple[float, ...], **extra: Any) -> dict[str, Any]:
    r = api.post(
        "/api/v1/sim/placement",
        role="operator",
        json={"translation_mm": list(pose[:3]), "rotation_deg": list(pose[3:])} | extra,
    )
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def register_and_acquire(api: Api, *, external_id: str = "PAT-0001") -> dict[str, int]:
    """LIMS: patient and sample; operator: a reference biopsy at ``REFERENCE_POSE``."""
    r = api.post("/api/v1/patients", role="lims", json={"external_id": external_id})
    assert r.status_code == 201, r.text
    patient_id = r.json()["id"]
    r = api.post(
        f"/api/v1/patients/{patient_id}/samples",
        role="lims",
        json={"label": "fly, left wing", "kind": "insect"},
    )
    assert r.status_code == 201, r.text
    sample_id = r.json()["id"]
    place(api, REFERENCE_POSE)
    r = api.post(f"/api/v1/samples/{sample_id}/biopsies", role="operator")
    assert r.status_code == 201, r.text
    return {"patient": patient_id, "sample": sample_id, "biopsy": r.json()["id"]}


def follow_events(api: Api, job_id: int, *, last_event_id: int | None = None) -> list[dict]:
    """Every event of the job's stream until it ends (the stream closes on a terminal state)."""
    extra = {} if last_event_id is None else {"Last-Event-ID": str(last_event_id)}
    with api.client.stream(
        "GET", f"/api/v1/jobs/{job_id}/events", headers=api.headers("viewer", extra)
    ) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        return list(parse_sse(r.iter_lines()))


def assert_problem(r: Any, status: int) -> dict[str, Any]:
    """``r`` is an RFC 9457 problem with this status; returns its body."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == status
    assert body["title"]
    assert body["detail"]
    assert "type" in body
    assert "Traceback" not in r.text
    return body  # type: ignore[no-any-return]


def prepare_reference(server: Any, *, external_id: str = "PAT-FAULT") -> dict[str, int]:
    """Over HTTP, against anything with ``client(role)`` (a live or a served server): a
    patient, a sample and a reference biopsy at ``REFERENCE_POSE``."""
    with server.client("operator") as c:
        patient = c.post("/api/v1/patients", json={"external_id": external_id}).json()
        sample = c.post(
            f"/api/v1/patients/{patient['id']}/samples", json={"label": "wing", "kind": "insect"}
        ).json()
        place = {"translation_mm": REFERENCE_POSE[:3], "rotation_deg": REFERENCE_POSE[3:]}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
        r = c.post(f"/api/v1/samples/{sample['id']}/biopsies")
        assert r.status_code == 201, r.text
        return {"patient": patient["id"], "sample": sample["id"], "biopsy": r.json()["id"]}
