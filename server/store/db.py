"""Opening the sessions database: engine, sessions, and Alembic migrations on open.

``open_database(data_dir)`` gives an embedded SQLite file ``<data_dir>/octservo.sqlite3``
(WAL journal, foreign keys enforced); any SQLAlchemy URL works instead, e.g.
``postgresql+psycopg://user@host/octservo`` for a lab with several rigs. Opening always runs
``alembic upgrade head``, so a new data dir gets the schema and an older one is migrated.

Alembic is configured in code (no ``alembic.ini``). To write a new revision after changing
the models::

    from alembic import command
    from server.store.db import alembic_config
    command.revision(alembic_config("sqlite:///scratch.sqlite3"), autogenerate=True,
                     message="what changed")

(upgrade the scratch database to head first, so autogenerate sees only the change).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import fcntl
import os
import sqlite3
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import orm
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool

from server.core.files import PRIVATE_FILE, create_private, private_mkdir
from server.store.audit import add_audit, commit
from server.store.models import JobState, ServoJob, utcnow

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
DB_FILENAME = "octservo.sqlite3"
#: How long a SQLite writer waits for another one (a servo loop and a request, say).
SQLITE_BUSY_TIMEOUT_S = 30.0


def default_url(data_dir: Path) -> str:
    return f"sqlite:///{(Path(data_dir) / DB_FILENAME).resolve().as_posix()}"


def alembic_config(url: str | None = None, *, connection: sa.Connection | None = None) -> Config:
    """An Alembic configuration for this package's migrations, without an ini file."""
    cfg = Config()
    cfg.set_main_option("script_location", MIGRATIONS_DIR.as_posix())
    cfg.set_main_option("path_separator", "os")
    if url is not None:
        # ConfigParser interpolation: a '%' in a password must be doubled.
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def _is_memory_sqlite(url: sa.URL) -> bool:
    return url.get_backend_name() == "sqlite" and url.database in (None, "", ":memory:")


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    if not isinstance(dbapi_connection, sqlite3.Connection):
        return
    cur = dbapi_connection.cursor()
    try:
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        # WAL: readers (the console) never block the writer (a servo job's trace).
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
    finally:
        cur.close()


def create_engine(url: str, *, echo: bool = False, **pool: Any) -> sa.Engine:
    """A SQLAlchemy engine; SQLite gets foreign keys, WAL and a busy timeout on every connect.
    ``pool``: the pool's sizes (``pool_size``, ``max_overflow``) for a file database."""
    parsed = sa.make_url(url)
    kwargs: dict[str, Any] = {"echo": echo} | (pool if not _is_memory_sqlite(parsed) else {})
    if _is_memory_sqlite(parsed):
        # One shared connection, else every connection would see its own empty database.
        kwargs |= {"poolclass": StaticPool, "connect_args": {"check_same_thread": False}}
    elif parsed.get_backend_name() != "sqlite":
        kwargs["pool_pre_ping"] = True
    if parsed.get_backend_name() == "sqlite" and not _is_memory_sqlite(parsed):
        _private_sqlite_files(Path(str(parsed.database)))
    engine = sa.create_engine(parsed, **kwargs)
    if parsed.get_backend_name() == "sqlite":
        sa.event.listen(engine, "connect", _sqlite_on_connect)
    return engine


def _private_sqlite_files(path: Path) -> None:
    """The database file 0600 before SQLite opens it, whatever the umask: SQLite creates a
    new one 0644 less the umask, and its -wal and -shm files with the database's own mode.
    Files of an older start are made 0600 too where this user owns them."""
    if str(path).startswith("file:"):  # a URI filename: SQLite's to open
        return
    if not path.exists() and path.parent.is_dir():
        os.close(create_private(path, exclusive=False))  # an empty file: a new database
        return
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        with contextlib.suppress(OSError):  # missing, or another user's
            if p.stat().st_uid == os.getuid() and p.stat().st_mode & 0o077:
                os.chmod(p, PRIVATE_FILE)


#: PostgreSQL advisory lock key of the migrations ("octservo" in ASCII, as a bigint).
MIGRATION_LOCK_KEY = 0x6F6374736572766F


def upgrade(engine: sa.Engine, revision: str = "head") -> None:
    """Run the Alembic migrations up to ``revision`` on ``engine``'s database.

    On PostgreSQL under an advisory lock held to the transaction's end: a lab's servers
    starting together on an empty database would otherwise create the same tables at once
    (one fails on a duplicate type); the second now waits, then finds the schema at head.
    On a SQLite file, the same under a lock file beside it (SQLite's own lock is taken only
    at the first write, after both have seen no ``alembic_version``). Within one process,
    migrations run one at a time (Alembic's script loading is not thread-safe)."""
    with _MIGRATING, _sqlite_migration_lock(engine), engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK_KEY})")
        command.upgrade(alembic_config(connection=connection), revision)


_MIGRATING = threading.Lock()


@contextlib.contextmanager
def _sqlite_migration_lock(engine: sa.Engine) -> Iterator[None]:
    if engine.dialect.name != "sqlite" or _is_memory_sqlite(engine.url):
        yield
        return
    lock_path = Path(str(engine.url.database) + ".migrate-lock")
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), PRIVATE_FILE)
    with os.fdopen(fd, "r+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def current_revision(engine: sa.Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


@dataclasses.dataclass
class Database:
    """An open sessions database: ``with db.session() as s: ...``."""

    url: str
    """SQLAlchemy URL."""
    data_dir: Path | None = None
    """Root of the bulk files, when opened through ``open_database``."""
    migrate: bool = True
    """Run ``alembic upgrade head`` on open."""
    echo: bool = False
    engine: sa.Engine = dataclasses.field(init=False)
    sessionmaker: orm.sessionmaker[Session] = dataclasses.field(init=False)
    _private_engines: list[sa.Engine] = dataclasses.field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.engine = create_engine(self.url, echo=self.echo)
        # expire_on_commit=False: the repository returns objects the API serialises after commit.
        self.sessionmaker = orm.sessionmaker(self.engine, expire_on_commit=False)
        if self.migrate:
            upgrade(self.engine)

    def session(self) -> Session:
        return self.sessionmaker()

    def private_sessionmaker(self) -> orm.sessionmaker[Session]:
        """Sessions on a connection of their own, outside the request pool: what the store
        writer and the emergency stop's token lookup use, so that requests holding every
        pooled connection cannot make them wait. (An in-memory SQLite database has only its
        one shared connection.)"""
        parsed = sa.make_url(self.url)
        if _is_memory_sqlite(parsed):
            return self.sessionmaker
        engine = create_engine(self.url, echo=self.echo, pool_size=1, max_overflow=1)
        self._private_engines.append(engine)
        return orm.sessionmaker(engine, expire_on_commit=False)

    def close(self) -> None:
        for engine in self._private_engines:
            engine.dispose()
        self.engine.dispose()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_database(data_dir: Path, url: str | None = None, *, echo: bool = False) -> Database:
    """Open (creating and migrating as needed) the store rooted at ``data_dir``.

    ``url`` None means the embedded SQLite file in ``data_dir``."""
    data_dir = Path(data_dir)
    private_mkdir(data_dir)
    return Database(url or default_url(data_dir), data_dir=data_dir, echo=echo)


def interrupted_words(was: JobState, *, reference_biopsy_id: int) -> str:
    """Why a job that the server's stop cut short ended, and what to do (a job that was not
    yet running never moved the robot)."""
    again = (
        f"start the repositioning again (POST /api/v1/biopsies/{reference_biopsy_id}/reposition)"
    )
    if was is not JobState.RUNNING:
        return f"the server stopped while the job was {was.value}, before it moved: {again}"
    return (
        f"the server stopped while the job was {was.value}: the robot may be anywhere on its "
        f"way (GET /api/v1/devices says where it is now); {again}: it measures the sample "
        "where it is"
    )


def mark_interrupted_jobs(
    session: Session,
    *,
    actor: str = "system",
    ended: Mapping[int, Mapping[str, Any]] | None = None,
    rig_id: str | None = None,
) -> int:
    """On server start: jobs an earlier process of this rig (``rig_id``; None: every rig) left
    queued or running become ``interrupted``, or take the end ``ended`` holds for them
    (``pending_job_ends``: the end a job reached while the store could not record it). Jobs of
    other rigs sharing the database are theirs to end. Returns how many; each is audited.
    Commits."""
    q = sa.select(ServoJob).where(ServoJob.state.in_([JobState.QUEUED, JobState.RUNNING]))
    if rig_id is not None:
        q = q.where(ServoJob.rig_id == rig_id)
    jobs = session.scalars(q).all()
    now = utcnow()
    for job in jobs:
        was = job.state
        end = (ended or {}).get(job.id)
        if end is not None:
            job.state = JobState(end["state"])
            job.reason = f"{end.get('reason') or job.state.value} (recorded at the next start)"
            job.iteration = max(job.iteration, int(end.get("iteration") or 0))
            job.error = end.get("error") or job.error
            job.remedy = end.get("remedy") or job.remedy
            job.bound = end.get("bound") or job.bound
            at = end.get("ended_at")
            job.ended_at = dt.datetime.fromisoformat(at) if at else now
            action = f"job.{job.state.value}"
        else:
            job.state = JobState.INTERRUPTED
            job.reason = interrupted_words(was, reference_biopsy_id=job.reference_biopsy_id)
            job.ended_at = now
            action = "job.interrupt"
        add_audit(
            session,
            actor=actor,
            action=action,
            target=f"job/{job.id}",
            detail={"was": was},
            rig_id=job.rig_id,
        )
    commit(session)
    return len(jobs)
