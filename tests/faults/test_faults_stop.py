"""Fault injection, issue 8 item 1: a stop nothing can starve, against a real `octservo serve`.

Before: 80 concurrent viewer downloads of a volume made the emergency stop take 30.8 s and
answer 500 (the request pool was exhausted), and the job stayed ``running`` in the database.
Now: the stops authenticate from the token cache and reach the rig on the event loop, the
downloads stream without a database session and are bounded (per token and in all), so the
stop answers at once, the robot halts and the job's end is recorded.
"""

from __future__ import annotations

import io
import json
import statistics
import time
import zipfile
from pathlib import Path
from typing import Any

import pytest
from kits.api_testkit import (
    assert_problem,
    make_settings,
    prepare_reference,
    register_and_acquire,
    running_app,
)
from kits.faults_kit import (
    start_download_load,
    start_job,
    wait_for,
    wait_iterations,
)
from kits.served import Served, served

from server.api.auth import Principal
from server.api.deps import BulkLimiter
from server.api.problems import ProblemError
from server.store import open_database
from server.store import repository as repo

pytestmark = pytest.mark.faults

DOWNLOADS = 120
VIEWER_TOKENS = 10
#: The issue's bound for the e-stop's answer under load: the median of ``ESTOP_REPEATS``
#: stops sent one after the other under the same load (one answer can lose a scheduling
#: round on a loaded 2-core machine; a starved stop loses all of them: 30 s before).
ESTOP_BOUND_S = 0.2
ESTOP_REPEATS = 5


def _viewer_tokens(srv: Served, n: int) -> list[str]:
    with srv.client("admin") as c:
        return [
            c.post("/api/v1/tokens", json={"name": f"viewer-{i}", "role": "viewer"}).json()["token"]
            for i in range(n)
        ]


def _under_load(
    srv: Served,
    biopsy_id: int,
    tokens: list[str],
    stop: tuple[str, str],
    out: Path,
    *,
    repeats: int = 1,
) -> dict[str, Any]:
    """``DOWNLOADS`` concurrent volume downloads from another process, then the stop
    ``(path, role)`` ``repeats`` times while they run: the first answer, the latencies, the
    downloads' outcomes."""
    url = f"{srv.api}/biopsies/{biopsy_id}/volume"
    load = start_download_load(url, tokens, n=DOWNLOADS, seconds=3.0, out=out)
    try:
        with srv.client(stop[1]) as c:
            assert c.get("/api/v1/health").status_code == 200  # connected before the load
            time.sleep(1.0)  # the downloads are in flight (or refused)
            latencies_s, answers = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                answers.append(c.post(stop[0]))
                latencies_s.append(time.perf_counter() - t0)
        assert load.wait(60) == 0
    finally:
        if load.poll() is None:
            load.kill()
    result = json.loads(out.read_text())
    return {
        "stop": answers[0],
        "latency_s": latencies_s[0],
        "median_latency_s": statistics.median(latencies_s),
        "latencies_s": latencies_s,
        "body": out.with_suffix(".json.zip"),
    } | result


def _stored_job(data_dir: Path, job_id: int) -> Any:
    with open_database(data_dir) as db, db.session() as s:
        return repo.get_job(s, job_id)


def test_the_stops_answer_at_once_under_120_viewer_downloads(tmp_path: Path) -> None:
    with served(tmp_path / "d") as srv:
        ids = prepare_reference(srv)
        tokens = _viewer_tokens(srv, VIEWER_TOKENS)

        # 1. A LIMS job stop: answers once the job has ended, the downloads notwithstanding.
        job = start_job(srv, ids["biopsy"])
        wait_iterations(srv, job["id"], 3)
        stop = (f"/api/v1/jobs/{job['id']}/stop", "lims")
        out = _under_load(srv, ids["biopsy"], tokens, stop, tmp_path / "load1.json")
        assert out["stop"].status_code == 200, out["stop"].text
        assert out["stop"].json()["state"] == "stopped"
        print(f"job stop under {DOWNLOADS} downloads: {out['latency_s'] * 1e3:.0f} ms")
        assert out["latency_s"] < 5.0  # it waits for the loop's current iteration to end

        # 2. The emergency stop: answers within the bound; the robot stops moving.
        job = start_job(srv, ids["biopsy"])
        wait_iterations(srv, job["id"], 3)
        stop = ("/api/v1/robot/stop", "operator")
        out = _under_load(
            srv, ids["biopsy"], tokens, stop, tmp_path / "load2.json", repeats=ESTOP_REPEATS
        )
        r = out["stop"]
        shown = ", ".join(f"{x * 1e3:.0f}" for x in out["latencies_s"])
        print(f"e-stops under {DOWNLOADS} downloads: {shown} ms")
        assert r.status_code == 200, r.text
        assert r.json()["stopped_job_id"] == job["id"]
        assert r.json()["fault"] is not None
        assert out["median_latency_s"] < ESTOP_BOUND_S, out["latencies_s"]
        assert out["latency_s"] < 1.0  # the first one, which ended the job, too

        with srv.client("viewer") as c:
            q_at_stop = c.get("/api/v1/devices").json()["robot"]["q"]
            ended = wait_for(
                "the job to end",
                lambda: (
                    (j := c.get(f"/api/v1/jobs/{job['id']}").json())["state"] != "running" and j
                ),
            )
            assert ended["state"] == "stopped"
            assert "emergency" in ended["reason"]
            time.sleep(0.2)  # 20 control steps of this job: nothing moves any more
            devices = c.get("/api/v1/devices").json()
            assert devices["robot"]["q"] == q_at_stop
            assert devices["hexapod"]["fault"] is not None
            assert devices["busy"] is None  # the rig is free

        # The database has the truth, not a ghost "running" job; the stop is audited.
        stored = wait_for(
            "the stored end",
            lambda: (j := _stored_job(srv.data_dir, job["id"])).state.terminal and j,
        )
        assert stored.state == "stopped"
        assert stored.iteration == ended["iteration"]
        with srv.client("admin") as c:
            audit = wait_for(  # one entry per stop, newest first; the oldest ended the job
                "the stops' audit",
                lambda: (
                    len(a := c.get("/api/v1/audit", params={"target": "rig/0"}).json()["items"])
                    >= ESTOP_REPEATS
                    and a
                ),
            )
            stops = [a for a in audit if a["action"] == "robot.stop"][:ESTOP_REPEATS]
            assert len(stops) == ESTOP_REPEATS
            assert stops[-1]["detail"]["stopped_job_id"] == job["id"]
            # (the later ones name it too while its loop is still finishing its step)
            assert {a["detail"]["stopped_job_id"] for a in stops} <= {job["id"], None}

        # The downloads were bounded (429 with Retry-After), and those let through are whole.
        statuses = set(out["statuses"])
        assert statuses <= {200, 429}, statuses
        assert 429 in statuses and 200 in statuses
        assert out["retry_after"] == ["5"]
        with zipfile.ZipFile(out["body"]) as z:
            assert z.testzip() is None
            assert ".zattrs" in z.namelist()
        assert srv.alive()


# -- in process ----------------------------------------------------------------------------


def test_the_stop_route_never_needs_the_request_pool(tmp_path: Path) -> None:
    """The e-stop authenticates from the token cache; a token the cache has not seen (made by
    another process) is looked up on the cache's own connection; a revoked one is refused at
    once."""
    settings = make_settings(tmp_path)
    with running_app(settings) as api:
        pool = api.ctx.db.engine.pool
        held = [pool.connect() for _ in range(pool.size() + pool._max_overflow)]  # type: ignore[attr-defined]
        try:  # every pooled connection taken: an ordinary lookup would wait 30 s
            r = api.post("/api/v1/robot/stop", role="operator")
            assert r.status_code == 200, r.text
            with open_database(tmp_path) as other, other.session() as s:
                secret = repo.create_token(s, name="cli-made", role="operator")
            r = api.client.post("/api/v1/robot/stop", headers={"Authorization": f"Bearer {secret}"})
            assert r.status_code == 200, r.text
            r = api.client.post("/api/v1/robot/stop", headers={"Authorization": "Bearer nope"})
            assert_problem(r, 401)
        finally:
            for connection in held:
                connection.close()
        created = api.post("/api/v1/tokens", json={"name": "op2", "role": "operator"}).json()
        bearer = {"Authorization": f"Bearer {created['token']}"}
        assert api.client.post("/api/v1/robot/stop", headers=bearer).status_code == 200
        assert api.delete(f"/api/v1/tokens/{created['id']}").status_code == 204
        assert_problem(api.client.post("/api/v1/robot/stop", headers=bearer), 401)
        assert_problem(api.client.get("/api/v1/devices", headers=bearer), 401)
        api.ctx.tokens.load()  # a refresh does not bring a revoked token back
        assert_problem(api.client.get("/api/v1/devices", headers=bearer), 401)
        assert api.ctx.writer.flush(10)
        audit = api.get("/api/v1/audit", params={"target": "rig/0"}).json()["items"]
        assert [a["action"] for a in audit] == ["robot.stop"] * 3


def test_bulk_downloads_are_bounded_per_token_and_in_all(tmp_path: Path) -> None:
    limiter = BulkLimiter(per_token=2, total=3)
    a, b = (
        Principal(token_id=i, name=n, role="viewer", token_hash="") for i, n in [(1, "a"), (2, "b")]
    )
    slots = [limiter.acquire(a), limiter.acquire(a)]
    with pytest.raises(ProblemError) as refused:
        limiter.acquire(a)
    assert refused.value.status == 429 and refused.value.headers == {"Retry-After": "5"}
    assert "'a' has 2 downloads" in refused.value.detail
    slots.append(limiter.acquire(b))
    with pytest.raises(ProblemError, match="3 downloads are in progress"):
        limiter.acquire(b)
    slots[0].release()
    slots[0].release()  # idempotent
    assert limiter.in_progress == 2
    limiter.acquire(b)
    with running_app(make_settings(tmp_path)) as api:
        ids = register_and_acquire(api)
        r = api.get(f"/api/v1/biopsies/{ids['biopsy']}/volume", role="viewer")
        assert r.status_code == 200
        with zipfile.ZipFile(io.BytesIO(r.content)) as z:
            assert z.testzip() is None
        assert api.ctx.bulk.in_progress == 0  # given back once sent
        r = api.get(f"/api/v1/biopsies/{ids['biopsy']}/cloud.ply", role="viewer")
        assert r.status_code == 200 and r.content.startswith(b"ply")
        assert int(r.headers["content-length"]) == len(r.content)
        assert api.ctx.bulk.in_progress == 0
