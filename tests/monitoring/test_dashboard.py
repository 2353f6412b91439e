"""The shipped Grafana dashboard reads at a glance (issue 26): every stat panel has thresholds
and value mappings (a fault shows red "FAULTED", not "1"), every time series panel a Grafana
unit, one quantity per panel (one unit, no count beside an RMSE), the per-DoF error, a block
of panels repeated per rig; the provisioning files point at it; the scrape example scrapes
two servers. Cheap: the files only (``test_prometheus.py`` runs the queries)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
DASHBOARD = DEPLOY / "grafana" / "octservo.json"
PROVISIONING = DEPLOY / "grafana" / "provisioning"
#: The Grafana unit ids the dashboard may use (Grafana's own, or a custom ``suffix:``).
UNITS = {"lengthmm", "degree", "s", "ops", "short", "none"}


def _dashboard() -> dict[str, Any]:
    return json.loads(DASHBOARD.read_text())  # type: ignore[no-any-return]


def _panels(kind: str) -> list[dict[str, Any]]:
    return [p for p in _dashboard()["panels"] if p["type"] == kind]


def _unit(panel: dict[str, Any]) -> str:
    return str(panel["fieldConfig"]["defaults"].get("unit") or "")


def test_every_stat_panel_has_thresholds_and_value_mappings() -> None:
    stats = _panels("stat")
    assert {p["title"] for p in stats} >= {
        "Job running",
        "Hexapod faulted",
        "Devices connected",
        "Store write failures (5 m)",
    }
    for p in stats:
        defaults = p["fieldConfig"]["defaults"]
        steps = defaults.get("thresholds", {}).get("steps", [])
        assert len(steps) >= 2, f"{p['title']}: no thresholds"
        assert defaults.get("mappings"), f"{p['title']}: no value mappings"
        assert defaults.get("color", {}).get("mode") == "thresholds", p["title"]
    (faulted,) = [p for p in stats if p["title"] == "Hexapod faulted"]
    (mapping,) = faulted["fieldConfig"]["defaults"]["mappings"]
    assert mapping["options"]["1"]["text"] == "FAULTED"
    assert mapping["options"]["1"]["color"] == "red"
    assert mapping["options"]["0"]["text"] == "OK"
    assert mapping["options"]["0"]["color"] == "green"


def test_every_time_series_panel_has_a_unit_and_one_quantity() -> None:
    series = _panels("timeseries")
    assert series
    for p in series:
        unit = _unit(p)
        assert unit in UNITS or unit.startswith("suffix:"), f"{p['title']}: unit {unit!r}"
        assert not p["fieldConfig"].get("overrides") or all(
            prop["id"] != "unit" for o in p["fieldConfig"]["overrides"] for prop in o["properties"]
        ), f"{p['title']}: a second unit on the panel"
        exprs = " ".join(t["expr"] for t in p["targets"])
        # One quantity per panel: no mm beside degrees, no count beside a residual.
        assert not ("_mm" in exprs and "_deg" in exprs), p["title"]
        assert not ("rejected" in exprs and "rmse" in exprs), p["title"]
        # A series in mm is shown in µm (a few µm read 0.004 mm) or in mm, never unitless.
        if re.search(r"_mm\b|_mm_bucket|_mm\{", exprs):
            assert unit in ("lengthmm", "suffix:µm"), p["title"]
            if unit == "suffix:µm":
                assert "1000" in exprs, f"{p['title']}: mm shown as µm without * 1000"
        if re.search(r"_deg\b|_deg_bucket|_deg\{", exprs):
            assert unit == "degree", p["title"]


def test_the_per_dof_error_is_shown_in_um_and_degrees() -> None:
    by_expr = {t["expr"].split("{")[0]: p for p in _panels("timeseries") for t in p["targets"]}
    assert _unit(by_expr["octservo_servo_dof_error_um"]) == "suffix:µm"
    assert _unit(by_expr["octservo_servo_dof_error_deg"]) == "degree"
    for name in ("octservo_servo_dof_error_um", "octservo_servo_dof_error_deg"):
        assert by_expr[name]["targets"][0]["legendFormat"] == "{{dof}}"


def test_jobs_ended_plots_each_state_as_its_own_series() -> None:
    (panel,) = [
        p for p in _panels("timeseries") if "octservo_jobs_ended_total" in p["targets"][0]["expr"]
    ]
    (target,) = panel["targets"]
    # By the state label, not a fixed list: a state added later (settled) shows when present.
    assert re.search(r"sum by \([^)]*\bstate\b", target["expr"]), target["expr"]
    assert "state=" not in target["expr"].replace(" ", "")
    assert target["legendFormat"] == "{{state}}"
    named = {o["matcher"]["options"] for o in panel["fieldConfig"]["overrides"]}
    assert {"converged", "settled", "failed", "interrupted", "stopped"} <= named


def test_a_block_of_panels_per_rig() -> None:
    dash = _dashboard()
    (rig,) = [v for v in dash["templating"]["list"] if v["name"] == "rig"]
    assert "octservo_rig_info" in rig["definition"] and rig["multi"] and rig["includeAll"]
    panels = dash["panels"]
    assert panels[0]["type"] == "row" and panels[0].get("repeat") == "rig", panels[0]
    # Grafana's repeated row holds every panel after it (no second row ends it).
    assert [p for p in panels if p["type"] == "row"] == [panels[0]]
    assert all('rig=~"$rig"' in t["expr"] for p in panels[1:] for t in p["targets"])
    ids = [p["id"] for p in panels]
    assert len(ids) == len(set(ids))


def test_grafana_provisioning_points_at_the_dashboard() -> None:
    datasources = yaml.safe_load((PROVISIONING / "datasources" / "prometheus.yml").read_text())
    (source,) = datasources["datasources"]
    assert source["type"] == "prometheus" and source["url"].startswith("http")
    # $__rate_interval is 4 scrape intervals: Grafana must know the interval Prometheus uses.
    scrape = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    assert source["jsonData"]["timeInterval"] == scrape["global"]["scrape_interval"]
    dashboards = yaml.safe_load((PROVISIONING / "dashboards" / "octservo.yml").read_text())
    (provider,) = dashboards["providers"]
    assert provider["type"] == "file"
    # The unit's checkout is /opt/octservo (deploy/octservo.service's ExecStart).
    unit = (DEPLOY / "octservo.service").read_text()
    checkout = re.search(r"ExecStart=(/\S+?)/\.venv/", unit)
    assert checkout is not None
    assert provider["options"]["path"] == f"{checkout.group(1)}/deploy/grafana"


def test_the_scrape_example_scrapes_two_servers() -> None:
    scrape = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    targets = [
        t
        for job in scrape["scrape_configs"]
        for group in job["static_configs"]
        for t in group["targets"]
    ]
    assert len(targets) >= 2 and len(set(targets)) == len(targets), targets
    for job in scrape["scrape_configs"]:
        assert job["metrics_path"] == "/metrics"
        assert job["authorization"]["type"] == "Bearer"
