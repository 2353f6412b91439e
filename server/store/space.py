"""The data dir's disk: free space, a reserve for critical writes, leftovers of killed writes.

- ``free_bytes`` and ``acquisition_bytes`` (an upper bound of what one biopsy takes) let the
  API refuse an acquisition before it starts rather than fail half-way.
- ``SpaceReserve``: a file of a few MiB made at startup. When a write fails for lack of
  space, the writes that must not fail (a job's end state, a delete and its audit) release
  it and retry, so that the disk can always be freed through the API.
- ``sweep_orphans``: biopsy folders no row references and ``.tmp-*`` leftovers of atomic
  writes (a process killed mid-write) are removed at startup.
- ``check_writable``: the data dir is usable, or one sentence says why not.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import shutil
import threading
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

from server.core.files import create_private, private_mkdir
from server.store.faults import NO_SPACE, storage_fault

log = logging.getLogger("octservo.store")

MiB = 1 << 20
RESERVE_NAME = ".octservo-reserve"
RESERVE_BYTES = 8 * MiB
#: Slack above the volume and the cloud: Zarr metadata, the database's rows and WAL growth.
MARGIN_BYTES = 4 * MiB
#: A leftover of ``files.atomic_writer``/``atomic_write_dir`` (``.<name>.tmp-<12 hex>``).
TMP_PATTERN = re.compile(r"^\..+\.tmp-[0-9a-f]{12}$")
TRASH_PREFIX = ".trash-"

T = TypeVar("T")


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the filesystem of ``path``."""
    st = os.statvfs(path)
    return int(st.f_bavail * st.f_frsize)


def acquisition_bytes(
    shape_xyz: tuple[int, int, int], *, itemsize: int = 1, extra_bytes: int = 0
) -> int:
    """An upper bound of the disk one biopsy of this grid takes: the raw volume (its Zarr
    chunks are compressed, but speckle barely compresses: 10 % for Blosc's headers), a cloud
    of one point per A-scan (3 doubles, an intensity, a colour: 31 B), the margin."""
    nx, ny, nz = shape_xyz
    raw = nx * ny * nz * itemsize
    cloud = nx * ny * 31 + 4096
    return int(raw * 1.1) + cloud + MARGIN_BYTES + int(extra_bytes)


def mib(n_bytes: float) -> str:
    return f"{n_bytes / MiB:.1f} MiB"


class SpaceReserve:
    """A file that holds ``size_bytes`` of the data disk for the writes that must succeed."""

    def __init__(self, data_dir: Path, *, size_bytes: int = RESERVE_BYTES) -> None:
        self.path = Path(data_dir) / RESERVE_NAME
        self.size_bytes = size_bytes
        self._lock = threading.Lock()

    @property
    def held(self) -> bool:
        return self.path.exists()

    def ensure(self) -> bool:
        """Create (or complete) the reserve when the disk has room for it and more; True when
        it is in place. Never raises."""
        with self._lock:
            try:
                if self.path.exists() and self.path.stat().st_size >= self.size_bytes:
                    return True
                if free_bytes(self.path.parent) < 2 * self.size_bytes:
                    return False
                with os.fdopen(create_private(self.path, exclusive=False), "wb") as f:
                    # Real blocks, not a sparse file: freeing it must free space.
                    if hasattr(os, "posix_fallocate"):
                        os.posix_fallocate(f.fileno(), 0, self.size_bytes)
                    else:  # pragma: no cover - not Linux
                        f.write(b"\0" * self.size_bytes)
                    f.flush()
                    os.fsync(f.fileno())
                return True
            except OSError as exc:
                log.warning("could not make the disk reserve: %s", exc)
                self.path.unlink(missing_ok=True)
                return False

    def release(self) -> bool:
        """Give the reserve's space back to the filesystem; True when there was one."""
        with self._lock:
            try:
                size = self.path.stat().st_size
                self.path.unlink()
            except FileNotFoundError:
                return False
            except OSError as exc:
                log.error("could not release the disk reserve: %s", exc)
                return False
        log.warning("the data disk is full: released the %s reserve for a write", mib(size))
        return True

    def critical(self, write: Callable[[], T]) -> T:
        """Run ``write``; when it fails for lack of space, release the reserve and run it once
        more (``write`` must be retryable: a transaction, or a write that cleans up)."""
        try:
            return write()
        except Exception as exc:
            if storage_fault(exc) is not NO_SPACE or not self.release():
                raise
        return write()


def check_writable(data_dir: Path) -> str | None:
    """None when ``data_dir`` can be created and written, else why not (the OS's words)."""
    path = Path(data_dir)
    try:
        private_mkdir(path)  # 0700, as the store makes every folder
        probe = path / f".octservo-probe-{uuid.uuid4().hex[:12]}"
        with open(probe, "xb") as f:
            f.write(b"ok")
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


@dataclasses.dataclass(frozen=True)
class Sweep:
    """What ``sweep_orphans`` removed."""

    paths: tuple[str, ...]
    """Relative to the data dir."""
    n_bytes: int

    @property
    def count(self) -> int:
        return len(self.paths)


def _size(path: Path) -> int:
    if path.is_symlink() or not path.is_dir():
        return path.lstat().st_size
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, name)).st_size
    return total


def _candidates(data_dir: Path, biopsies_dir: str, referenced: set[str]) -> Iterable[Path]:
    root = data_dir / biopsies_dir
    # Leftovers of atomic writes, two levels deep (the data dir, meshes/, biopsies/<id>/);
    # never inside a stored OME-Zarr tree.
    for parent in [data_dir, *(p for p in data_dir.iterdir() if p.is_dir() and p != root)]:
        yield from (p for p in parent.iterdir() if TMP_PATTERN.match(p.name))
    if not root.is_dir():
        return
    for entry in root.iterdir():
        if entry.name not in referenced:
            yield entry  # a folder no row references (or a delete's trash)
        elif entry.is_dir():
            yield from (p for p in entry.iterdir() if TMP_PATTERN.match(p.name))


def sweep_orphans(data_dir: Path, *, biopsies_dir: str, referenced: Iterable[str]) -> Sweep:
    """Remove what no row references under ``<data_dir>/<biopsies_dir>/`` (``referenced``:
    the folder names rows point to) and every ``.tmp-*`` leftover. Call at startup only,
    before anything writes."""
    data_dir = Path(data_dir)
    referenced = set(referenced)
    root = data_dir / biopsies_dir
    for trash in root.glob(f"{TRASH_PREFIX}*") if root.is_dir() else ():
        name = trash.name.removeprefix(TRASH_PREFIX)
        if name in referenced and not (root / name).exists():
            # A delete that died before its commit: the row is there, so are the files.
            os.rename(trash, root / name)
            log.warning("put back the files of %s/%s (a delete did not finish)", root.name, name)
    removed: list[str] = []
    n_bytes = 0
    for path in list(_candidates(data_dir, biopsies_dir, referenced)):
        try:
            size = _size(path)
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
        except OSError as exc:
            log.warning("could not remove the leftover %s: %s", path, exc)
            continue
        removed.append(path.relative_to(data_dir).as_posix())
        n_bytes += size
    return Sweep(paths=tuple(removed), n_bytes=n_bytes)
