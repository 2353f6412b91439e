"""``GET /api/v1/jobs/{id}`` of a running job, answered before the router (``job_reads``):
the same answer as the route's, byte for byte and header for header, the latest state each
time; everything it does not answer (a token not cached, a query string, a cookie, a job no
longer held) reaches the route as before."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from kits.api_testkit import (
    NEAR_POSE,
    assert_problem,
    make_settings,
    place,
    register_and_acquire,
    running_app,
)

from server.api.job_reads import HeldJobReads

#: Slow and steady: the job keeps running while the test reads it.
SLOW = {"strategy": "paper", "control_step_s": 0.01, "max_iterations": 1000, "k_diverging": 100}


def _answered(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Records, per request, whether the middleware answered it (True) or passed it on."""
    seen: list[bool] = []
    original = HeldJobReads._answer

    def spy(self: HeldJobReads, scope: Any) -> bytes | None:
        body = original(self, scope)
        if scope["type"] == "http" and scope["path"].startswith("/api/v1/jobs/"):
            seen.append(body is not None)
        return body

    monkeypatch.setattr(HeldJobReads, "_answer", spy)
    return seen


def _headers(r: Any) -> dict[str, str]:
    return {k: v for k, v in r.headers.items() if k not in ("date", "server")}


def test_a_held_job_is_read_without_the_router_as_the_route_reads_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    answered = _answered(monkeypatch)
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        place(api, NEAR_POSE)
        iterated = threading.Event()
        r = api.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", role="lims", json=SLOW)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        path = f"/api/v1/jobs/{job_id}"
        active = api.ctx.runner.active
        active.loop.subscribe(lambda _record: iterated.set())
        try:
            assert iterated.wait(30)
            # Freeze the job's state between the two reads: compare like with like.
            held = api.ctx.runner.held(job_id)
            with held.lock:
                fast = api.get(path, role="viewer")
                api.client.cookies.clear()
                routed = api.client.get(
                    path, headers={"Cookie": f"octservo_token={api.tokens['viewer']}"}
                )
            assert answered[-2:] == [True, False]
            assert fast.status_code == routed.status_code == 200
            assert fast.content == routed.content
            assert _headers(fast) == _headers(routed)
            assert fast.headers["x-frame-options"] == "DENY"  # the outer middlewares ran
            # The latest state each time, not the first one cached.
            first = fast.json()["iteration"]
            iterated.clear()
            assert iterated.wait(30) and iterated.wait(30)
            again = api.get(path, role="viewer")
            assert answered[-1] is True and again.json()["iteration"] > first
            # Not answered here: the route answers as before.
            assert_problem(api.get(path, role=None, headers={"Authorization": "Bearer x"}), 401)
            assert api.get(path + "?x=1", role="admin").json()["id"] == job_id
            assert answered[-2:] == [False, False]
        finally:
            api.post(f"/api/v1/jobs/{job_id}/stop", role="lims", json={})
        deadline = time.monotonic() + 30
        while api.ctx.runner.held(job_id) is not None:  # until the store has recorded its end
            assert time.monotonic() < deadline
            time.sleep(0.02)
        ended = api.get(path, role="viewer")  # the store's state, via the route
        assert ended.status_code == 200 and ended.json()["state"] == "stopped"
        assert answered[-1] is False
