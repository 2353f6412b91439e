"""Every query of the shipped Grafana dashboard, through a real Prometheus (Debian's binary)
scraping two real ``octservo serve`` with different rig ids (issue 26): no query errs, each
one returns a number for each rig, and only for that rig.

Some queries can only have data after an event, which the test makes happen (``NEEDS``): the
per-DoF error while a job runs; the error norms and ICP's residual after a first iteration;
the per-iteration timings and the estimate noise after iterations in the last 5 minutes; the
convergence panels after a job converged in the last hour. Before any job, exactly those
have no data. A fault (an emergency stop on one rig) turns that rig's Hexapod faulted to 1,
ends its per-DoF series and counts its job's end, while the other rig goes on.

Prometheus must see the servers before their first job: a counter or a histogram first
scraped already past 0 shows no increase. Skips without ``prometheus`` unless
``OCTSERVO_REQUIRE_PROMETHEUS=1`` (CI's ``.ci/run``): there it fails."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import missing_or_skip
from kits.api_testkit import prepare_reference
from kits.faults_kit import start_job, wait_for, wait_iterations
from kits.prometheus_kit import Prometheus, finite, prometheus, prometheus_unavailable
from kits.served import Served, served

pytestmark = pytest.mark.faults

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
RIGS = ("rig-a", "rig-b")
SCRAPE_S = 1.0
#: Grafana's $__rate_interval: at least 4 scrape intervals.
RATE_INTERVAL = f"{4 * SCRAPE_S:g}s"

RUNNING = "a job running now"
ITERATED = "an iteration since the server started"
RECENT = "iterations in the last 5 minutes"
CONVERGED = "a job converged in the last hour"
#: The panels whose queries have data only after an event (panel title -> event).
NEEDS = {
    "Translation error per DoF": RUNNING,
    "Rotation error per DoF (θu)": RUNNING,
    "Translation error |t|": ITERATED,
    "Rotation error |θu|": ITERATED,
    "ICP residual": ITERATED,
    "Rig time per iteration (p90)": RECENT,
    "Compute period per iteration (p90)": RECENT,
    "Stage time (p90)": RECENT,
    "Estimate innovation, translation (p90)": RECENT,
    "Estimate innovation, rotation (p90)": RECENT,
    "Convergence time, rig time": CONVERGED,
    "Iterations to converge (mean)": CONVERGED,
}


def dashboard_queries() -> list[tuple[str, str]]:
    """(panel title, expression) of every target in the dashboard."""
    dash = json.loads((DEPLOY / "grafana" / "octservo.json").read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] for t in p.get("targets", [])]


def substitute(expr: str, rig: str) -> str:
    """The query Grafana sends for one rig's block (a repeated row: ``$rig`` one value)."""
    out = expr.replace("$__rate_interval", RATE_INTERVAL).replace("$rig", rig)
    assert "$" not in out, f"a dashboard variable the test does not know: {expr}"
    return out


def evaluate(prom: Prometheus, rig: str) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Each dashboard query for ``rig``: its series that have a number."""
    return {(t, e): finite(prom.query(substitute(e, rig))) for t, e in dashboard_queries()}


def until(what: str, check: Callable[[], list[str]], *, timeout_s: float = 60.0) -> None:
    """Poll ``check`` (what is still wrong) until it is empty; fail with what is left."""
    deadline = time.monotonic() + timeout_s
    while (left := check()) and time.monotonic() < deadline:
        time.sleep(SCRAPE_S / 2)
    assert not left, f"after {timeout_s} s, {what}: {left}"


def value(prom: Prometheus, title: str, rig: str, **labels: str) -> float:
    """The one number the panel ``title`` shows for ``rig`` (and ``labels``)."""
    (expr,) = [e for t, e in dashboard_queries() if t == title]
    series = [
        s
        for s in finite(prom.query(substitute(expr, rig)))
        if all(s["metric"].get(k) == v for k, v in labels.items())
    ]
    assert len(series) == 1, (title, rig, labels, series)
    return float(series[0]["value"][1])


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[tuple[dict[str, Served], Prometheus]]:
    why = prometheus_unavailable()
    if why is not None:
        missing_or_skip("prometheus", why)
    with contextlib.ExitStack() as stack:
        # One after the other: started together they took longer here (2 busy cores).
        servers = {
            rig: stack.enter_context(served(tmp_path / rig, extra_args=["--rig-id", rig]))
            for rig in RIGS
        }
        prom = stack.enter_context(prometheus(servers, tmp_path / "prometheus", scrape_s=SCRAPE_S))
        yield servers, prom


def test_the_scrape_example_is_a_valid_prometheus_config(tmp_path: Path) -> None:
    """deploy/prometheus.yml as ``promtool`` reads it (its token file made up here)."""
    if shutil.which("promtool") is None:
        missing_or_skip("prometheus", prometheus_unavailable() or "no promtool")
    config = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    token = tmp_path / "token"
    token.write_text("a-viewer-token")
    for job in config["scrape_configs"]:
        job["authorization"]["credentials_file"] = str(token)
    path = tmp_path / "prometheus.yml"
    path.write_text(yaml.safe_dump(config))
    r = subprocess.run(
        ["promtool", "check", "config", str(path)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stdout + r.stderr


def _job_end(srv: Served, job_id: int) -> dict[str, Any]:
    with srv.client("viewer") as c:
        return wait_for(  # type: ignore[no-any-return]
            f"job {job_id} to end",
            lambda: (
                (j := c.get(f"/api/v1/jobs/{job_id}").json())["state"] not in ("queued", "running")
                and j
            ),
            timeout_s=120,
        )


def _missing(prom: Prometheus, *, needs: bool) -> list[str]:
    """The queries (of the panels that need no event, or of all) without data for a rig, or
    with another rig's series."""
    out = []
    for rig in RIGS:
        for (title, expr), series in evaluate(prom, rig).items():
            if not needs and title in NEEDS:
                continue
            if not series:
                out.append(f"{rig}: {title}: {expr}")
            elif any(s["metric"].get("rig") != rig for s in series):
                out.append(f"{rig}: {title}: another rig's series {series}")
    return out


def _check_before_jobs(prom: Prometheus) -> None:
    """Both rigs listed by the Rig variable; data for every query but those of ``NEEDS``,
    none for those."""
    dash = json.loads((DEPLOY / "grafana" / "octservo.json").read_text())
    (rig_var,) = [v for v in dash["templating"]["list"] if v["name"] == "rig"]
    assert rig_var["definition"] == "label_values(octservo_rig_info, rig)"
    until(
        "the Rig variable's values",
        lambda: sorted(set(RIGS) - set(prom.label_values("rig", "octservo_rig_info"))),
    )
    until("queries without data before any job", lambda: _missing(prom, needs=False))
    for rig in RIGS:
        have = [(t, e) for (t, e), s in evaluate(prom, rig).items() if t in NEEDS and s]
        assert not have, f"{rig}: data before the event NEEDS names: {have}"


def _check_while_jobs_run(prom: Prometheus) -> None:
    """Every query has data for each rig; what the stat panels and the per-DoF error show."""
    until("queries without data while jobs run", lambda: _missing(prom, needs=True))
    print(f"{len(dashboard_queries())} queries x {len(RIGS)} rigs, all with data")
    for rig in RIGS:
        assert value(prom, "Job running", rig) == 1.0
        assert value(prom, "Hexapod faulted", rig) == 0.0
        assert value(prom, "Devices connected", rig, device="scanner") == 1.0
        assert value(prom, "Devices connected", rig, device="hexapod") == 1.0
        # The first converged job counts (its counter was at 0 before it).
        assert value(prom, "Jobs ended / h, by state", rig, state="converged") > 0.5
        assert value(prom, "Iterations to converge (mean)", rig) >= 1.0
        dofs = {
            s["metric"]["dof"]
            for (t, _), series in evaluate(prom, rig).items()
            if "per DoF" in t
            for s in series
        }
        assert dofs == {"tx", "ty", "tz", "rx", "ry", "rz"}, dofs


def _check_the_fault(prom: Prometheus, ended: dict[str, Any]) -> None:
    """rig-b stopped (``ended`` its job's end), rig-a still running."""
    per_dof = dict(dashboard_queries())["Translation error per DoF"]

    def wrong() -> list[str]:
        out = []
        if value(prom, "Hexapod faulted", "rig-b") != 1.0:
            out.append("rig-b not FAULTED")
        if prom.query(substitute(per_dof, "rig-b")):
            out.append("rig-b's per-DoF error still there")
        if value(prom, "Job running", "rig-b") != 0.0:
            out.append("rig-b's job still running")
        if value(prom, "Jobs ended / h, by state", "rig-b", state=ended["state"]) <= 0.5:
            out.append(f"rig-b's {ended['state']} end not counted")
        return out

    until("what the stop should show", wrong)
    assert value(prom, "Hexapod faulted", "rig-a") == 0.0
    assert value(prom, "Job running", "rig-a") == 1.0
    assert len(finite(prom.query(substitute(per_dof, "rig-a")))) == 3


def test_every_dashboard_query_has_data_for_each_rig(
    lab: tuple[dict[str, Served], Prometheus],
) -> None:
    servers, prom = lab
    titles = {t for t, _ in dashboard_queries()}
    assert set(NEEDS) <= titles, set(NEEDS) - titles
    _check_before_jobs(prom)
    # The events: a job that converges on each rig, then one that runs until stopped.
    refs = {rig: prepare_reference(srv)["biopsy"] for rig, srv in servers.items()}
    jobs = {rig: start_job(srv, refs[rig], slow=False)["id"] for rig, srv in servers.items()}
    for rig, srv in servers.items():
        job = _job_end(srv, jobs[rig])
        assert job["state"] == "converged", job
    slow = {rig: start_job(srv, refs[rig], slow=True)["id"] for rig, srv in servers.items()}
    for rig, srv in servers.items():
        wait_iterations(srv, slow[rig], 3)
    _check_while_jobs_run(prom)
    # The fault: an emergency stop on rig-b only.
    with servers["rig-b"].client("operator") as c:
        assert c.post("/api/v1/robot/stop").status_code == 200
    _check_the_fault(prom, _job_end(servers["rig-b"], slow["rig-b"]))
    with servers["rig-a"].client("operator") as c:
        assert c.post("/api/v1/robot/stop").status_code == 200
    for srv in servers.values():
        assert "Traceback" not in srv.log(), srv.log()
