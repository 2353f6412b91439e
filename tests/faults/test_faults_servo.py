"""Fault injection, servo verdicts (issue 8, items 2 and 3), against a real ``octservo serve``:
the requests that oscillated and ran into a limit cycle are refused with the reason; a
verdict the server gives is checked against its own stored trace (``converged`` only where
the error norms earn it); the paper's method at the quarter preset, which was reported
``converged`` 87 µm / 3.2° off, now ends on a verdict its data supports."""

from __future__ import annotations

import math
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from kits.api_testkit import prepare_reference
from kits.served import Served, served

from server.bench.soak import BAD_KINDS

pytestmark = pytest.mark.faults

OSCILLATING, LIMIT_CYCLE = BAD_KINDS["oscillating"], BAD_KINDS["limit-cycle"]  # issue 8's
PUT_BACK = {"translation_mm": [4.4, 4.1, 1.1], "rotation_deg": [2, -1, 14]}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Served, int]]:
    with served(tmp_path_factory.mktemp("faults-servo") / "d") as s:
        yield s, prepare_reference(s)["biopsy"]


@pytest.mark.parametrize("body", [OSCILLATING, LIMIT_CYCLE], ids=["λΔt=1.95", "λΔt=1.98"])
def test_reported_gains_are_refused_with_the_reason(server: tuple[Served, int], body) -> None:
    s, biopsy = server
    with s.client("lims") as c:
        r = c.post(f"/api/v1/biopsies/{biopsy}/reposition", json=body)
        assert r.status_code == 422, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        detail = r.json()["detail"]
        assert "calibration" in detail and "smaller gains" in detail
        assert c.get("/api/v1/devices").json()["busy"] is None  # nothing was started


def _follow(c: httpx.Client, job_id: int) -> dict:
    with c.stream("GET", f"/api/v1/jobs/{job_id}/events", timeout=120) as r:
        assert r.status_code == 200
        for _ in r.iter_lines():
            pass  # the stream closes on the terminal state
    return c.get(f"/api/v1/jobs/{job_id}").json()


def _norms(error: list[float]) -> tuple[float, float]:
    return float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))


def assert_verdict_earned(c: httpx.Client, job: dict) -> None:
    """``converged`` only when the stored trace's error norms meet the job's own criterion:
    the mean norm of the last k accepted iterations and the last one within tolerance."""
    if job["state"] != "converged":
        return
    rows = c.get(f"/api/v1/jobs/{job['id']}/trace").json()["rows"]
    accepted = [r for r in rows if not r["extra"].get("rejected")]
    k, params = job["params"]["k_converged"], job["params"]
    norms = np.array([_norms(r["error"]) for r in accepted[-k:]])
    assert len(norms) == k
    assert norms[-1, 0] <= params["tol_t_mm"] and norms[-1, 1] <= params["tol_r_deg"]
    assert norms[:, 0].mean() <= params["tol_t_mm"] and norms[:, 1].mean() <= params["tol_r_deg"]


@pytest.mark.parametrize("method", ["pca", "pca+icp"])
def test_every_verdict_is_earned_by_the_stored_errors(
    server: tuple[Served, int], method: str
) -> None:
    s, biopsy = server
    with s.client("operator") as c:
        assert c.post("/api/v1/sim/placement", json=PUT_BACK).status_code == 200
        # The paper's verdict (the mean of k) is what assert_verdict_earned recomputes.
        body = {"method": method, "strategy": "paper"}
        r = c.post(f"/api/v1/biopsies/{biopsy}/reposition", json=body)
        assert r.status_code == 202, r.text
        job = _follow(c, r.json()["id"])
        assert job["state"] in ("converged", "settled", "failed"), job
        assert job["reason"]
        assert_verdict_earned(c, job)
        if job["state"] == "failed":  # the paper's method: its noise exceeds the tolerance
            assert any(w in job["reason"] for w in ("too noisy", "oscillat", "not converged"))
        elif job["state"] == "settled":  # its norms met the tolerance, its own bound did not
            assert job["reason"].startswith("back within ±"), job["reason"]
        else:
            assert "error norms" in job["reason"]
        assert math.isfinite(job["iteration"])
