"""A throwaway Prometheus for the monitoring tests: Debian's ``prometheus`` binary (``apt-get
install --no-install-recommends prometheus``; any service the package starts is not used) on
a free loopback port, its own config and TSDB in a temporary folder, scraping ``octservo
serve`` processes (``served.py``) with their viewer tokens; queries through its HTTP API."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
import subprocess
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import httpx
import yaml

from kits.served import Served, free_port, stop_process

STARTUP_TIMEOUT_S = 30.0


def prometheus_unavailable() -> str | None:
    """Why no Prometheus can run here, or None."""
    if shutil.which("prometheus") is None:
        return (
            "Debian's prometheus is not installed "
            "(apt-get install --no-install-recommends prometheus; scripts/install.sh --test does)"
        )
    return None


@dataclasses.dataclass
class Prometheus:
    """A running Prometheus: its URL, its log, a client of its HTTP API."""

    url: str
    log_path: Path
    client: httpx.Client
    """One connection for the many queries a test polls with (a client each costs more than
    the query on a loaded machine)."""

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def query(self, expr: str) -> list[dict[str, Any]]:
        """``expr``'s instant vector now (``/api/v1/query``); an error fails with its words."""
        r = self.client.get("/api/v1/query", params={"query": expr})
        body = r.json()
        if r.status_code != 200 or body.get("status") != "success":
            raise AssertionError(f"{expr}: {r.status_code} {body.get('error', body)}")
        assert body["data"]["resultType"] == "vector", (expr, body["data"]["resultType"])
        return body["data"]["result"]  # type: ignore[no-any-return]

    def label_values(self, label: str, match: str) -> list[str]:
        """Grafana's ``label_values(match, label)`` (``/api/v1/label/<label>/values``)."""
        r = self.client.get(f"/api/v1/label/{label}/values", params={"match[]": match})
        body = r.json()
        assert r.status_code == 200 and body["status"] == "success", body
        return body["data"]  # type: ignore[no-any-return]


def finite(result: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The series of an instant vector whose value is a number (not NaN, not ±Inf): what
    Grafana draws."""
    return [s for s in result if math.isfinite(float(s["value"][1]))]


def scrape_config(
    servers: Mapping[str, Served], folder: Path, *, scrape_s: float
) -> dict[str, Any]:
    """One scrape job per server (each has its own database, so its own viewer token)."""
    jobs = []
    for name, srv in servers.items():
        token = folder / f"{name}.token"
        token.write_text(srv.tokens["viewer"])
        token.chmod(0o600)
        jobs.append(
            {
                "job_name": name,
                "metrics_path": "/metrics",
                "authorization": {"type": "Bearer", "credentials_file": str(token)},
                "static_configs": [{"targets": [srv.url.removeprefix("http://")]}],
            }
        )
    interval = f"{scrape_s:g}s"
    return {
        "global": {"scrape_interval": interval, "evaluation_interval": interval},
        "scrape_configs": jobs,
    }


@contextlib.contextmanager
def prometheus(
    servers: Mapping[str, Served], folder: Path, *, scrape_s: float = 1.0
) -> Iterator[Prometheus]:
    """Start Prometheus scraping ``servers`` (name -> server) every ``scrape_s``; stop it after."""
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "prometheus.yml"
    config.write_text(yaml.safe_dump(scrape_config(servers, folder, scrape_s=scrape_s)))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = folder / "prometheus.log"
    binary = shutil.which("prometheus")
    assert binary is not None, prometheus_unavailable()
    args = [
        binary,
        f"--config.file={config}",
        f"--storage.tsdb.path={folder / 'tsdb'}",
        f"--web.listen-address=127.0.0.1:{port}",
        "--log.level=warn",
    ]
    with open(log_path, "wb") as log_file:
        process = subprocess.Popen(args, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if process.poll() is not None:
                raise RuntimeError(
                    f"prometheus exited ({process.returncode}):\n{log_path.read_text()}"
                )
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/-/ready", timeout=2.0).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"prometheus not ready in {STARTUP_TIMEOUT_S} s:\n{log_path.read_text()}"
                )
            time.sleep(0.2)
        with httpx.Client(base_url=url, timeout=10.0) as client:
            yield Prometheus(url=url, log_path=log_path, client=client)
    finally:
        stop_process(process)
