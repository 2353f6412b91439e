"""A connection flood from a process of its own (its work must not slow the measurement):
``n`` TCP connections to a server, from a given source address, each sending the same
beginning of a request and then nothing, held until the server closes them or the flood's
time is up. What each connection got back and when it was closed land in a JSON file. One
code for ``octservo bench estop`` and the fault tests (``tests/kits/flood_kit.py``).

The kinds (issue 22): ``idle`` sends nothing; ``head`` half a request header block; ``body``
a POST's whole header block with ``Content-Length: 64`` and 32 bytes of its body."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import resource
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

__all__ = ["FD_MARGIN", "KINDS", "Flood", "FloodKind", "FloodUnavailable", "fd_room", "flood"]

FloodKind = Literal["idle", "head", "body"]
KINDS: tuple[FloodKind, ...] = ("idle", "head", "body")
#: File descriptors the flood process needs beyond its sockets (the interpreter, its pipes).
FD_MARGIN = 64


class FloodUnavailable(RuntimeError):
    """This machine cannot hold the flood's sockets (its file-descriptor limit)."""


FLOOD_SCRIPT = r"""
import json, resource, selectors, socket, sys, time

host, port, n, kind, path, source, out_path, hold_s = sys.argv[1:9]
port, n, hold_s = int(port), int(n), float(hold_s)
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
want = n + 64
if soft < want:
    if hard != resource.RLIM_INFINITY and hard < want:
        print(f"nofile {hard}", flush=True)
        sys.exit(3)
    resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
head = (f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
        "Content-Length: 64\r\n\r\n").encode()
sent = {"idle": b"", "head": f"GET {path} HTTP/1.1\r\nHost: {host}\r\nX-Flood: ".encode(),
        "body": head + b'{"external_id": "FLOOD-000000000'}[kind]
sel = selectors.DefaultSelector()
opened, answers = {}, {}
t_start = time.monotonic()
failed = 0
for i in range(n):
    s = socket.socket()
    try:
        if source:
            s.bind((source, 0))
        s.settimeout(5.0)
        s.connect((host, port))
        if sent:
            s.sendall(sent)
    except OSError:
        failed += 1
        s.close()
        continue
    s.setblocking(False)
    opened[s] = time.monotonic()
    sel.register(s, selectors.EVENT_READ)
ready_at = time.monotonic()
print(f"ready {len(opened)} {failed} {ready_at - t_start:.3f}", flush=True)
closed = {}
deadline = ready_at + hold_s
while len(closed) < len(opened) and time.monotonic() < deadline:
    for key, _ in sel.select(timeout=max(0.0, min(0.5, deadline - time.monotonic()))):
        s = key.fileobj
        try:
            data = s.recv(65536)
        except (ConnectionResetError, BrokenPipeError, OSError):
            data = b""
        if data:
            answers[s] = answers.get(s, b"") + data
            continue
        closed[s] = time.monotonic()
        sel.unregister(s)
statuses = {}
for s in opened:
    a = answers.get(s, b"")
    status = a.split(b" ", 2)[1].decode() if a.startswith(b"HTTP/") else ("none" if not a else "?")
    statuses[status] = statuses.get(status, 0) + 1
open_after = lambda t: sum(1 for s in opened if s not in closed or closed[s] - ready_at > t)
sample = next((a for a in answers.values() if b"503" in a.split(b"\r\n", 1)[0]), b"")
doc = {
    "opened": len(opened),
    "failed": failed,
    "ready_s": ready_at - t_start,
    "still_open": len(opened) - len(closed),
    "closed_after_s": sorted(closed[s] - opened[s] for s in closed),
    "open_after_2s": open_after(2.0),
    "statuses": statuses,
    "sample_503": sample.decode("latin-1"),
}
with open(out_path, "w") as f:
    json.dump(doc, f)
for s in opened:
    s.close()
"""


def fd_room(n: int) -> str | None:
    """Why this process's children cannot hold ``n`` sockets (None: they can)."""
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < n + FD_MARGIN:
        return f"the file-descriptor limit (ulimit -Hn) is {hard}; the flood needs {n + FD_MARGIN}"
    return None


@dataclasses.dataclass
class Flood:
    """A running flood: its process, when its connections were all open, its results."""

    process: subprocess.Popen[str]
    out: Path
    opened: int
    ready_s: float

    def result(self, *, timeout_s: float) -> dict[str, Any]:
        """Wait for the flood's end (its connections closed or its time up); its results."""
        self.process.wait(timeout_s)
        assert self.process.returncode == 0, self.process.returncode
        doc: dict[str, Any] = json.loads(self.out.read_text())
        return doc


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
    """``n`` connections of ``kind`` to ``url`` from ``source`` (an address of this host, e.g.
    ``127.0.0.2``, another peer than the measuring client; empty: the system's choice), open
    once the block starts; the process is killed if the block leaves it running.
    ``FloodUnavailable`` where the file-descriptor limit leaves no room for them."""
    why = fd_room(n)
    if why is not None:
        raise FloodUnavailable(why)
    host, port = url.removeprefix("http://").rsplit(":", 1)
    args = [sys.executable, "-c", FLOOD_SCRIPT, host, port, str(n), kind, path, source, str(out)]
    process = subprocess.Popen([*args, str(hold_s)], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout is not None
        line = process.stdout.readline().split()
        if line and line[0] == "nofile":
            raise FloodUnavailable(
                f"the flood cannot raise its file-descriptor limit (hard {line[1]})"
            )
        if not line or line[0] != "ready":
            raise RuntimeError(f"the flood did not start: {line}")
        yield Flood(process=process, out=out, opened=int(line[1]), ready_s=float(line[3]))
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
