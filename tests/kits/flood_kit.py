"""The connection flood of the fault tests: ``server.bench.flood`` (one code with
``octservo bench estop``), skipping where this machine cannot hold its sockets."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.bench import flood as _flood
from server.bench.flood import FD_MARGIN, KINDS, Flood, FloodKind, fd_room

__all__ = ["FD_MARGIN", "KINDS", "Flood", "FloodKind", "fd_room", "flood"]


@contextlib.contextmanager
def flood(
    url: str,
    *,
    kind: FloodKind,
    n: int,
    out: Path,
    path: str = "/api/v1/patients",
    source: str = "",
    hold_s: float = 40.0,
) -> Iterator[Flood]:
    """``server.bench.flood.flood``; the test skipped where the flood cannot hold ``n``
    sockets."""
    try:
        with _flood.flood(
            url, kind=kind, n=n, out=out, path=path, source=source, hold_s=hold_s
        ) as f:
            yield f
    except _flood.FloodUnavailable as exc:
        pytest.skip(str(exc))
