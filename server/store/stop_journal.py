"""The emergency stops' audit journal: a stop's audit entry made durable by one write to a
file made and preallocated when the server starts (issue 27).

Why: an e-stop is answered only once its audit entry is on disk (a crash after the answer
must still find it). Its own file (``pending.keep_audit_locally``: a new file, a write, an
fsync, a rename, the folder's fsync) is ten system calls on the answer's path, each letting go
of the GIL, which under a flood's event loop takes up to a switch interval or more to get
back: the file took p50 / p95 / p99 7 / 26 / 44 ms of the answer at load 2-4 (measured, a
real ``serve`` under ``bench estop``'s floods). Here it is one ``pwrite`` to a file opened
with ``O_DSYNC``: the call returns once the slot's bytes are on the disk.

What is durable, exactly: the file is written whole (zeros) and fsync'ed, with its folder,
before the first stop, so a slot's write allocates nothing and changes no size (ext4, xfs:
an overwrite of written blocks); ``O_DSYNC`` makes ``pwrite`` return only once its data and
what a read of it needs are stable (POSIX synchronized I/O data integrity). A slot torn by a
crash mid-write fails its CRC and is skipped: its stop was never answered.

A slot (``SLOT_BYTES``): ``MAGIC``, its state (1 kept, 2 in the database: marked when the
store writer has written it, unsynced, since a replay is idempotent), the JSON's length and
CRC-32, the JSON, zeros. A journal holds ``SLOTS`` stops; a full one is followed by a new one
(that stop pays the old cost) and removed once all its entries are in the database. The next
start replays what a journal kept (``pending.replay_pending_audits``) and removes it; a live
server's journal is locked (``flock``) and left alone by another server's start on the same
data dir. An entry larger than a slot takes its own file, as before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import os
import struct
import threading
import uuid
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from server.core.files import fsync_dir, private_mkdir

__all__ = [
    "JOURNAL_GLOB",
    "KEPT",
    "SLOTS",
    "SLOT_BYTES",
    "JournalSlot",
    "StopJournal",
    "attach",
    "claimed",
    "journal_for",
    "read_journal",
]

log = logging.getLogger("octservo.store")

SLOT_BYTES = 4096
SLOTS = 256
MAGIC = b"OSJ1"
KEPT, WRITTEN = 1, 2
_HEAD = struct.Struct("<4sBII")  # magic, state, length, crc32
JOURNAL_GLOB = "journal-*.bin"


@dataclasses.dataclass(frozen=True)
class JournalSlot:
    """Where one entry was kept: its journal and slot."""

    journal: _Journal
    index: int


class _Journal:
    """One preallocated file, opened ``O_DSYNC`` and locked."""

    def __init__(self, folder: Path) -> None:
        private_mkdir(folder)
        self.path = folder / f"journal-{uuid.uuid4().hex}.bin"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.pwrite(fd, bytes(SLOT_BYTES * SLOTS), 0)
            os.fsync(fd)
            fsync_dir(folder)
            fsync_dir(folder.parent)
            # Linux's F_SETFL ignores O_DSYNC: a second open has it (the lock stays this
            # open file's, ``_locked``)
            self.fd = os.open(self.path, os.O_RDWR | os.O_DSYNC | os.O_CLOEXEC)
        except BaseException:
            os.close(fd)
            self.path.unlink(missing_ok=True)
            raise
        self._locked = fd
        self.used = 0
        self.written = 0

    def close(self, *, remove: bool) -> None:
        if remove:
            self.path.unlink(missing_ok=True)
        os.close(self.fd)
        os.close(self._locked)


class StopJournal:
    """The journal of one data dir's server (see the module docstring). Thread-safe."""

    def __init__(self, data_dir: Path, *, folder: str) -> None:
        self._folder = Path(data_dir) / folder
        self._lock = threading.Lock()
        self._now = _Journal(self._folder)
        self._full: list[_Journal] = []

    def keep(self, entry: Mapping[str, Any]) -> JournalSlot | None:
        """``entry`` on disk when this returns; None when it is larger than a slot (the
        caller keeps it in a file of its own). OSError when the disk refuses it."""
        data = json.dumps(dict(entry)).encode()
        if _HEAD.size + len(data) > SLOT_BYTES:
            return None
        with self._lock:
            if self._now.used >= SLOTS:  # rare: a new file on this stop's path
                fresh = _Journal(self._folder)  # OSError: this one stays full
                self._full.append(self._now)
                self._now = fresh
            journal = self._now
            index = journal.used
            journal.used += 1
        slot = _HEAD.pack(MAGIC, KEPT, len(data), zlib.crc32(data)) + data
        os.pwrite(journal.fd, slot, index * SLOT_BYTES)
        return JournalSlot(journal, index)

    def written(self, slot: JournalSlot) -> None:
        """The store writer has ``slot``'s entry: marked so (a full journal whose every entry
        is in the database is removed)."""
        journal = slot.journal
        with contextlib.suppress(OSError):
            os.pwrite(journal.fd, bytes([WRITTEN]), slot.index * SLOT_BYTES + len(MAGIC))
        with self._lock:
            journal.written += 1
            done = journal in self._full and journal.written >= SLOTS
            if done:
                self._full.remove(journal)
        if done:
            journal.close(remove=True)

    def close(self) -> None:
        """Closed (its files stay for the next start unless every entry was written)."""
        with self._lock:
            journals, self._full = [*self._full, self._now], []
        for j in journals:
            j.close(remove=j.written >= j.used)

    def pending(self) -> int:
        """Entries kept and not yet in the database."""
        with self._lock:
            return sum(j.used - j.written for j in (*self._full, self._now))


def read_journal(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """Each whole slot of the journal at ``path``: (state, entry); torn or empty ones
    skipped."""
    raw = Path(path).read_bytes()
    for at in range(0, len(raw) - _HEAD.size + 1, SLOT_BYTES):
        magic, state, length, crc = _HEAD.unpack_from(raw, at)
        if magic != MAGIC or length > SLOT_BYTES - _HEAD.size:
            continue
        data = raw[at + _HEAD.size : at + _HEAD.size + length]
        if zlib.crc32(data) != crc:
            log.warning("skipping a torn slot of the stop journal %s", Path(path).name)
            continue
        with contextlib.suppress(ValueError):
            yield state, json.loads(data)


@contextlib.contextmanager
def claimed(path: Path) -> Iterator[bool]:
    """Whether the journal at ``path`` is no live server's (its lock taken meanwhile)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


# -- one journal per data dir (its server's) ------------------------------------------------
_JOURNALS: dict[Path, StopJournal] = {}
_JOURNALS_LOCK = threading.Lock()


def attach(data_dir: Path, journal: StopJournal | None) -> None:
    """Make ``journal`` the one of ``data_dir``'s stops (None: none, closed by its owner)."""
    keys = {Path(data_dir), Path(data_dir).resolve()}
    with _JOURNALS_LOCK:
        for key in keys:
            if journal is None:
                _JOURNALS.pop(key, None)
            else:
                _JOURNALS[key] = journal


def journal_for(data_dir: Path) -> StopJournal | None:
    """The journal attached to ``data_dir`` (as it was named: no system call on a stop's
    path; else resolved)."""
    with _JOURNALS_LOCK:
        found = _JOURNALS.get(Path(data_dir))
    if found is None:
        key = Path(data_dir).resolve()
        with _JOURNALS_LOCK:
            found = _JOURNALS.get(key)
    return found
