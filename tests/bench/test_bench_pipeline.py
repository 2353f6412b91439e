"""``octservo bench pipeline``: the pose pipeline's compute against one numpy pass over the
same volumes, in the same run (the ratio is the figure; no time is asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from server.bench.pipeline import bench_pipeline

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("method", ["pca", "pca+icp"])
def test_bench_pipeline_reports_the_ratio_to_a_numpy_pass(method: str) -> None:
    doc = bench_pipeline(preset="quarter", method=method, runs=2)
    assert doc["realism"] == "rig"  # the hardest level unless asked otherwise
    assert doc["numpy_pass_ms"] > 0 and doc["median_ms"] > 0
    # The figures are rounded to 0.01 ms (a quarter-preset pass is ~0.05 ms): the ratio must
    # lie within what the rounding of each allows, plus its own rounding to 0.01.
    half = 0.005
    median, numpy_pass = doc["median_ms"], doc["numpy_pass_ms"]
    low = (median - half) / (numpy_pass + half) - half
    high = (median + half) / max(numpy_pass - half, 1e-9) + half
    assert low <= doc["ratio_to_numpy_pass"] <= high, (low, doc["ratio_to_numpy_pass"], high)
    assert {"surface", "segment", "pca", "total"} <= set(doc["stages_ms"])
    assert (doc["stages_ms"].get("icp", 0.0) > 0) == (method == "pca+icp")
    assert doc["peak_rss_mb"] > 0 and doc["n_points"] > 50
    assert doc["jit_warmup_s"] >= 0  # the surface kernel compiled before, never in a run


def test_the_cli_writes_the_json(tmp_path: Path) -> None:
    out = tmp_path / "p.json"
    r = subprocess.run(
        [sys.executable, "-m", "server.cli", "bench", "pipeline", "--preset", "quarter",
         "--runs", "1", "--method", "pca+icp", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    for key in ("preset", "method", "median_ms", "p90_ms", "numpy_pass_ms",
                "ratio_to_numpy_pass", "stages_ms", "peak_rss_mb"):  # fmt: skip
        assert key in doc
