"""deploy/: the Grafana dashboard queries only metrics the server exports, the systemd unit's
command line is one ``octservo serve`` parses and its sandbox leaves it the directories it
writes, the unit is hardened (``systemd-analyze security`` exposure at most 3.0), the scrape
example is valid YAML-ish config."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath
from types import SimpleNamespace

import pytest
from kits import seccomp_kit
from kits.api_testkit import prepare_reference
from kits.faults_kit import start_job, wait_for
from kits.served import served

from server.cli import build_parser
from server.services.metrics import Metrics
from server.store import open_database

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_the_dashboard_uses_only_exported_metrics(tmp_path: Path) -> None:
    with open_database(tmp_path / "d") as db:
        metrics = Metrics(db, rig_id="rig-7")
        # What a running server has: devices and a store writer watched, a job ended.
        device = SimpleNamespace(connected=True, fault=None)
        writer = SimpleNamespace(failures=0, backlog=lambda: 0)
        metrics.watch(hexapod=device, scanner=device, writer=writer)
        metrics.jobs_ended.labels(state="converged")
        metrics.stage.labels(stage="acquire")
        # A job running: the per-DoF error exists only then.
        metrics.dof_error_um.labels(dof="tx").set(1.0)
        metrics.dof_error_deg.labels(dof="rx").set(0.1)
        text = metrics.render().decode()
    exported = {line.split("{")[0].split()[0] for line in text.splitlines() if line[:1] != "#"}
    assert exported, text
    assert all('rig="rig-7"' in line for line in text.splitlines() if line[:1] not in "#")
    dash = json.loads((DEPLOY / "grafana" / "octservo.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]  # a row has none
    used = set(re.findall(r"octservo_[a-z_]+", " ".join(exprs)))
    histograms = {n.removesuffix("_bucket") for n in exported if n.endswith("_bucket")}
    missing = [n for n in used if n not in exported and n not in histograms]
    assert not missing, missing
    assert all('rig=~"$rig"' in e for e in exprs)


UNIT = DEPLOY / "octservo.service"
#: The most ``systemd-analyze security`` may rate the unit (0 safe … 10 exposed; 8.7 before
#: issue 22's hardening).
MAX_EXPOSURE = 3.0


def _unit_settings() -> dict[str, list[str]]:
    """Each ``Key=value`` of the unit's [Service] section (continuation lines joined)."""
    text = UNIT.read_text().replace("\\\n", " ")
    service = text.split("[Service]", 1)[1].split("\n[", 1)[0]
    settings: dict[str, list[str]] = {}
    for line in service.splitlines():
        if line.strip() and not line.lstrip().startswith("#") and "=" in line:
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def test_the_systemd_unit_runs_serve_with_its_rig_file() -> None:
    unit = _unit_settings()
    (exec_start,) = unit["ExecStart"]
    argv = shlex.split(exec_start)
    assert argv[0].endswith("/octservo")
    args = build_parser().parse_args(argv[1:])
    assert (args.command, args.rig) == ("serve", "/etc/octservo/rig.toml")
    # The sandbox leaves writable only the state and cache directories: the data dir must be
    # in the first, numba's cache in the second (the package under /opt is read-only).
    assert unit["ProtectSystem"] == ["strict"]
    (state,) = unit["StateDirectory"]
    assert PurePosixPath(args.data_dir).is_relative_to(PurePosixPath("/var/lib", state))
    (cache,) = unit["CacheDirectory"]
    numba = [e.split("=", 1)[1] for e in unit["Environment"] if e.startswith("NUMBA_CACHE_DIR=")]
    assert numba and PurePosixPath(numba[0]).is_relative_to(PurePosixPath("/var/cache", cache))
    assert unit["UMask"] == ["0077"]


def test_the_systemd_unit_is_hardened() -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    r = subprocess.run(
        [tool, "security", "--offline=yes", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    found = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout)
    assert found is not None, r.stdout + r.stderr
    exposure = float(found.group(1))
    assert exposure <= MAX_EXPOSURE, r.stdout
    # What the product needs stays allowed: TCP (hexapod, API, viser, PostgreSQL, S3) and Unix
    # sockets; numba's JIT needs memory made executable after it is written.
    unit = _unit_settings()
    assert unit["RestrictAddressFamilies"] == ["AF_INET AF_INET6 AF_UNIX"]
    assert unit.get("MemoryDenyWriteExecute", ["false"]) == ["false"]


def test_the_scrape_example_sends_a_bearer_token() -> None:
    text = (DEPLOY / "prometheus.yml").read_text()
    assert "metrics_path: /metrics" in text
    assert "type: Bearer" in text


@pytest.mark.faults
def test_serve_runs_under_the_units_system_call_filter(tmp_path: Path) -> None:
    """The unit's SystemCallFilter= (seccomp, emulated by ``seccomp_kit``) leaves the server
    all it needs: a reference, a repositioning that converges, its follow-up's comparison
    and slices, the downloads, the 3D view, an emergency stop, a clean stop."""
    why = seccomp_kit.unavailable()
    if why is not None:
        pytest.skip(why)
    wrap = [sys.executable, seccomp_kit.__file__, str(UNIT), "--"]
    with served(tmp_path / "d", wrap=wrap, viser=True) as srv:
        status = Path(f"/proc/{srv.process.pid}/status").read_text()
        assert re.search(r"^Seccomp:\s+2$", status, re.M), status  # the filter is on
        ids = prepare_reference(srv)
        job = start_job(srv, ids["biopsy"], slow=False)
        with srv.client("viewer") as c:
            done = wait_for(
                "the job to end",
                lambda: (
                    (j := c.get(f"/api/v1/jobs/{job['id']}").json())["state"]
                    not in ("queued", "running")
                    and j
                ),
                timeout_s=120,
            )
            assert done["state"] == "converged", done
            fu = done["followup_biopsy_id"]
            for url in (
                f"/api/v1/biopsies/{fu}/comparison",
                f"/api/v1/biopsies/{fu}/comparison/slices",
                f"/api/v1/biopsies/{fu}/comparison/map",
                f"/api/v1/biopsies/{ids['biopsy']}/volume",
                f"/api/v1/biopsies/{ids['biopsy']}/cloud.ply",
                "/metrics",
            ):
                assert c.get(url).status_code == 200, url
        with srv.client("operator") as c:
            assert c.post("/api/v1/robot/stop").status_code == 200
    assert srv.process.returncode == 0, srv.log()
    assert "Traceback" not in srv.log(), srv.log()
