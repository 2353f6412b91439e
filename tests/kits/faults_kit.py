"""Helpers of the fault-injection suites (``-m faults``): a reference biopsy and a slow job
over a real ``octservo serve`` (``served.py``), polling, and a small filesystem of its own
(a tmpfs mount: a disk that really fills up or turns read-only)."""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from kits.api_testkit import NEAR_POSE
from kits.served import Served

MiB = 1 << 20


def start_job(srv: Served, biopsy_id: int, *, slow: bool = True) -> dict[str, Any]:
    """Place the sample near the reference and start a repositioning: ``slow`` (0.5 % of
    the rotation error per iteration: it runs until stopped) or the default one (~30
    iterations)."""
    with srv.client("operator") as c:
        place = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
        body = (
            {
                "strategy": "paper",
                "control_step_s": 0.01,
                "max_iterations": 1000,
                "k_diverging": 100,
            }
            if slow
            else {}
        )
        r = c.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
        assert r.status_code == 202, r.text
        return r.json()  # type: ignore[no-any-return]


def wait_for(what: str, probe: Callable[[], Any], *, timeout_s: float = 30.0) -> Any:
    """``probe()``'s first truthy value, polled; fails the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def wait_iterations(srv: Served, job_id: int, n: int) -> dict[str, Any]:
    with srv.client("viewer") as c:
        return wait_for(  # type: ignore[no-any-return]
            f"job {job_id} to reach iteration {n}",
            lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["iteration"] >= n and j,
        )


@contextlib.contextmanager
def small_disk(path: Path, *, size_mib: int) -> Iterator[Path]:
    """A tmpfs of ``size_mib`` mounted at ``path`` (root only; the test is skipped, with the
    reason, where mounting is impossible)."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mib}m", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[Path]:
    """``path`` (a folder) read-only while in the block: a read-only bind mount onto itself
    (what a store on a disk remounted read-only looks like to the server)."""
    r = subprocess.run(["mount", "--bind", str(path), str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot bind-mount here ({r.stderr.strip() or r.returncode})")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(path)], check=True)
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def remount(path: Path, mode: str) -> None:
    """Turn the mount at ``path`` read-only (``ro``) or writable again (``rw``)."""
    subprocess.run(["mount", "-o", f"remount,{mode}", str(path)], check=True)


def fill(path: Path) -> Path:
    """Write a file in ``path`` until its filesystem is full; returns the file."""
    filler = path / "filler.bin"
    block = b"\xff" * MiB
    with open(filler, "wb", buffering=0) as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(block)
        with contextlib.suppress(OSError):  # the last few kB
            while True:
                f.write(b"\xff" * 4096)
    return filler


# -- a load generator in a process of its own (its work must not slow the measurement) -----

LOAD_SCRIPT = """
import asyncio, json, sys, time
import httpx

url, out_path, n, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
tokens = sys.argv[5:]

async def main():
    statuses, retry_after, first = [], set(), {}
    deadline = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=n + 10, max_keepalive_connections=n)
    async with httpx.AsyncClient(timeout=60.0, limits=limits) as client:
        async def download(i):
            headers = {"Authorization": f"Bearer {tokens[i % len(tokens)]}"}
            while time.monotonic() < deadline:  # a download let through is repeated
                r = await client.get(url, headers=headers)
                statuses.append(r.status_code)
                if r.status_code == 429:  # honours Retry-After: not again within the run
                    retry_after.add(r.headers.get("retry-after", ""))
                    return
                first.setdefault("body", r.content)
        await asyncio.gather(*(download(i) for i in range(n)))
    with open(out_path + ".zip", "wb") as f:
        f.write(first.get("body", b""))
    with open(out_path, "w") as f:
        json.dump({"statuses": statuses, "retry_after": sorted(retry_after)}, f)

asyncio.run(main())
"""


def start_download_load(
    url: str, tokens: list[str], *, n: int, seconds: float, out: Path
) -> subprocess.Popen[bytes]:
    """``n`` concurrent GETs of ``url`` (a bulk download) from another process for
    ``seconds``; its results land in ``out`` (JSON) and ``out.zip`` (one body)."""
    import sys

    args = [sys.executable, "-c", LOAD_SCRIPT, url, str(out), str(n), str(seconds), *tokens]
    return subprocess.Popen(args)
