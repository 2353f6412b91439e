"""The code base stays ruff-clean and keeps its layers (configuration in pyproject.toml)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _tool(name: str) -> str:
    """A tool of the test extra, beside this interpreter (CI fails, not skips, without it)."""
    path = shutil.which(name) or str(Path(sys.executable).with_name(name))
    if not Path(path).exists():
        pytest.fail(f"{name} is not installed (pip install -e '.[test]')")
    return path


def test_ruff_check_is_clean() -> None:
    proc = subprocess.run([_tool("ruff"), "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_layers_hold() -> None:
    """``lint-imports``: no import up a layer, no import circle, no web framework below the
    API, the numba twins apart from their oracles (contracts in pyproject.toml). Run from the
    repository root, so a worktree checks its own ``server``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [_tool("lint-imports"), "--no-cache"], cwd=ROOT, capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr
