"""One live server per rig: a lease on the rig id, held while the server runs.

Two servers driving one hexapod is the hazard; a second one that marks the first's running
job ``interrupted`` while its robot moves is the lie. So ``octservo serve`` takes the rig's
lease before anything listens, and a second server for a held rig refuses to start, naming
the holder (host, port, since when). Only the holder marks its rig's jobs interrupted.

The lock is one the holder's death releases by itself:

- PostgreSQL (a lab's shared database): a session-level advisory lock on a connection of the
  lease's own (``pg_try_advisory_lock``). A holder that dies closes that connection and the
  lock goes with it; a holder whose machine dies is dropped by the server once its TCP
  keepalives go unanswered (set on that session: about 25 s).
- SQLite (one data dir): an exclusive ``flock`` on a file beside the database, released by
  the kernel when the holder's process ends.

Beside the lock, the ``rig_lease`` row says who holds it (host, port, pid, data dir, since)
and a heartbeat every few seconds says it still runs; the refusal quotes it. A PostgreSQL
lease whose connection breaks (the database restarted) is taken again at the next heartbeat,
or reported lost (``RigLease.lost``) when another server took it meanwhile.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import fcntl
import hashlib
import logging
import os
import socket
import threading
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.store.db import Database, create_engine
from server.store.models import RigLeaseRow, utcnow

log = logging.getLogger("octservo.store")

#: How often the holder refreshes its row (and checks its PostgreSQL lock connection).
HEARTBEAT_S = 5.0
#: PostgreSQL drops a holder's lock session after this much silence (keepalives: idle,
#: interval, count): a holder machine that died frees its rig within about 25 s.
PG_KEEPALIVES = {"tcp_keepalives_idle": 10, "tcp_keepalives_interval": 5, "tcp_keepalives_count": 3}
_LOCAL_LOCKS: dict[str, threading.Lock] = {}
"""In-memory SQLite databases: one lock per rig id in this process."""
_LOCAL_GUARD = threading.Lock()


class RigLeaseHeld(RuntimeError):
    """Another live server holds the rig; the message names it."""


@dataclasses.dataclass(frozen=True)
class Holder:
    """Who a lease is for."""

    host: str
    port: int | None
    pid: int
    data_dir: str

    @classmethod
    def this_process(cls, *, port: int | None, data_dir: Path, host: str | None = None) -> Holder:
        return cls(
            host=host or socket.gethostname(),
            port=port,
            pid=os.getpid(),
            data_dir=str(Path(data_dir).resolve()),
        )


def holder_words(row: RigLeaseRow | None, *, now: dt.datetime | None = None) -> str:
    """ "octservo on HOST:PORT (pid N, data dir D) since T (heard from S s ago)"."""
    if row is None:
        return "another octservo process (it has not said which yet)"
    now = now or utcnow()
    where = row.host if row.port is None else f"{row.host}:{row.port}"
    ago_s = max((now - row.heartbeat_at).total_seconds(), 0.0)
    return (
        f"octservo on {where} (pid {row.pid}, data dir {row.data_dir}) since "
        f"{row.since:%Y-%m-%d %H:%M:%S} UTC (heard from {ago_s:.0f} s ago)"
    )


class RigLease:
    """The rig's lease, held from ``acquire`` until ``release`` (idempotent)."""

    def __init__(self, db: Database, rig_id: str, holder: Holder, *, owns_db: bool = False) -> None:
        self.db, self.rig_id, self.holder = db, rig_id, holder
        self._owns_db = owns_db
        """Close ``db`` on release (or when acquiring fails)."""
        self.lost: str | None = None
        """Why this server no longer holds the rig (None while it does)."""
        self._since = utcnow()
        self._lock: _Lock = _lock_for(db, rig_id)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def held(self) -> bool:
        return self.lost is None and self._lock.held

    def acquire(self) -> RigLease:
        """Take the lease or raise RigLeaseHeld naming the holder; then keep it alive."""
        try:
            if not self._lock.try_acquire():
                raise RigLeaseHeld(self._refusal())
            try:
                self._write_row()
            except BaseException:
                self._lock.release()
                raise
        except BaseException:
            if self._owns_db:
                self.db.close()
            raise
        self._thread = threading.Thread(
            target=self._heartbeat, name=f"rig-lease-{self.rig_id}", daemon=True
        )
        self._thread.start()
        return self

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=HEARTBEAT_S + 1.0)
            self._thread = None
        if self._lock.held:
            # The row says who holds the rig: it goes with the holder.
            with contextlib.suppress(Exception), self.db.session() as s:
                s.execute(
                    sa.delete(RigLeaseRow).where(
                        RigLeaseRow.rig_id == self.rig_id, RigLeaseRow.pid == self.holder.pid
                    )
                )
                s.commit()
            self._lock.release()
        if self._owns_db:
            self._owns_db = False
            self.db.close()

    def __enter__(self) -> RigLease:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    # -- internals ------------------------------------------------------------------------------
    def _refusal(self) -> str:
        try:
            with self.db.session() as s:
                row = s.get(RigLeaseRow, self.rig_id)
        except Exception:  # the lock says it is held; who, the row would have said
            row = None
        return (
            f"rig {self.rig_id!r} is already served by {holder_words(row)}; two servers must "
            "not drive one robot: stop that server first, or serve this one under another "
            "rig id (--rig-id)"
        )

    def _write_row(self) -> None:
        now = utcnow()
        h = self.holder
        with self.db.session() as s:
            row = s.get(RigLeaseRow, self.rig_id)
            if row is None:
                row = RigLeaseRow(rig_id=self.rig_id)
                s.add(row)
            row.host, row.port, row.pid, row.data_dir = h.host, h.port, h.pid, h.data_dir
            row.since, row.heartbeat_at = self._since, now
            s.commit()

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            if self.lost is not None:
                continue  # a lost lease is not taken back behind the operator's back
            why = self._lock.check()
            if why is not None:
                self.lost = why
                log.critical("rig %s: %s; restart this server", self.rig_id, why)
                continue
            try:
                self._write_row()
            except Exception as exc:  # the lock holds; the row is news only
                log.warning("rig %s: refreshing its lease row failed (%r)", self.rig_id, exc)


def acquire_rig_lease(
    db: Database, rig_id: str, holder: Holder, *, owns_db: bool = False
) -> RigLease:
    """The rig's lease, taken (RigLeaseHeld naming the holder when another server has it).
    ``owns_db``: the lease closes ``db`` when released (or when it cannot be taken)."""
    return RigLease(db, rig_id, holder, owns_db=owns_db).acquire()


def lease_holder(db: Database, rig_id: str) -> RigLeaseRow | None:
    """Who serves ``rig_id`` now, as its row says (None: nobody said so)."""
    with db.session() as s:
        row = s.get(RigLeaseRow, rig_id)
        if row is not None:
            s.expunge(row)
        return row


# -- the locks --------------------------------------------------------------------------------
class _Lock:
    held: bool = False

    def try_acquire(self) -> bool:
        raise NotImplementedError

    def check(self) -> str | None:
        """None while held; else why it was lost."""
        return None

    def release(self) -> None:
        raise NotImplementedError


def _lock_for(db: Database, rig_id: str) -> _Lock:
    url = sa.make_url(db.url)
    if url.get_backend_name() == "postgresql":
        return _PgAdvisoryLock(db.url, rig_id)
    database = url.database or ""
    if database in ("", ":memory:") or database.startswith("file::memory:"):
        return _ProcessLock(f"{db.url}#{rig_id}")
    return _FileLock(Path(database).with_name(f"{Path(database).name}.rig-{rig_id}.lock"))


class _ProcessLock(_Lock):
    def __init__(self, key: str) -> None:
        with _LOCAL_GUARD:
            self._lock = _LOCAL_LOCKS.setdefault(key, threading.Lock())

    def try_acquire(self) -> bool:
        self.held = self._lock.acquire(blocking=False)
        return self.held

    def release(self) -> None:
        if self.held:
            self.held = False
            self._lock.release()


class _FileLock(_Lock):
    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def try_acquire(self) -> bool:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd, self.held = fd, True
        return True

    def release(self) -> None:
        fd, self._fd, self.held = self._fd, None, False
        if fd is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


class _PgAdvisoryLock(_Lock):
    def __init__(self, url: str, rig_id: str) -> None:
        self._engine = create_engine(url, pool_size=1, max_overflow=0)
        digest = hashlib.sha256(f"octservo-rig:{rig_id}".encode()).digest()
        self._key = int.from_bytes(digest[:8], "big", signed=True)
        self._conn: Any = None

    def try_acquire(self) -> bool:
        conn = self._engine.connect().execution_options(isolation_level="AUTOCOMMIT")
        try:
            for name, value in PG_KEEPALIVES.items():
                conn.execute(sa.text(f"SET {name} = {int(value)}"))
            got = bool(
                conn.execute(sa.text("SELECT pg_try_advisory_lock(:k)"), {"k": self._key}).scalar()
            )
        except BaseException:
            conn.close()
            raise
        if not got:
            conn.close()
            return False
        self._conn, self.held = conn, True
        return True

    def check(self) -> str | None:
        try:
            self._conn.execute(sa.text("SELECT 1"))
            return None
        except Exception as exc:
            log.warning("the rig lease's database connection broke (%r); taking it again", exc)
        with contextlib.suppress(Exception):
            self._conn.close()
        self.held = False
        try:
            if self.try_acquire():
                return None
        except Exception as exc:
            return f"the lease could not be confirmed: the database does not answer ({exc!r})"
        return "another server took this rig's lease while the database connection was down"

    def release(self) -> None:
        conn, self._conn, self.held = self._conn, None, False
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": self._key})
            conn.close()
        self._engine.dispose()
