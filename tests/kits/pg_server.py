"""A throwaway PostgreSQL server for the tests: ``initdb`` into a temporary folder, ``pg_ctl``
on a free loopback port, trust authentication, no Unix socket, stopped (and its folder
removed) at the end. About 1.5 s to start; each test then gets a database of its own
(``CREATE DATABASE``, ~50 ms), so the tests share one server and never each other's rows.

Why not pytest-postgresql: it needs mirakuru and port-for beside psycopg and its own option
set, for what is 80 lines here; this also runs as root (CI does), where ``initdb`` refuses
to, by starting the server as the ``postgres`` user that Debian's package creates.

The binaries: ``$OCTSERVO_PG_BIN``, else the newest ``/usr/lib/postgresql/*/bin`` (Debian
keeps them off the PATH), else ``initdb``/``pg_ctl`` on the PATH.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

#: Speed over durability: a test database dies with the test.
FAST = ("-c", "fsync=off", "-c", "synchronous_commit=off", "-c", "full_page_writes=off")


def find_bin_dir() -> Path | None:
    """Where ``initdb`` and ``pg_ctl`` are, or None when PostgreSQL is not installed."""
    env = os.environ.get("OCTSERVO_PG_BIN")
    candidates = [Path(env)] if env else []
    debian = sorted(
        Path("/usr/lib/postgresql").glob("*/bin"),
        key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
    )
    candidates += list(reversed(debian))
    found = shutil.which("pg_ctl")
    if found:
        candidates.append(Path(found).resolve().parent)
    for c in candidates:
        if (c / "initdb").is_file() and (c / "pg_ctl").is_file():
            return c
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclasses.dataclass
class PgServer:
    """A running server: ``url(dbname)`` gives a SQLAlchemy URL, ``new_database()`` one more."""

    port: int
    user: str
    ctl: list[str] = dataclasses.field(default_factory=list)
    """``pg_ctl -D DATA`` as its user, to kill and start this server again."""
    options: str = ""

    def kill(self) -> None:
        """Stop it the hard way (``-m immediate``: every connection dropped, as a crash)."""
        subprocess.run([*self.ctl, "-m", "immediate", "-w", "stop"], check=True, **_QUIET)

    def start(self) -> None:
        """Start it again (the same data and port) after ``kill``."""
        subprocess.run(
            [*self.ctl, "-o", self.options, "-w", "-t", "60", "start"], check=True, **_QUIET
        )

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{dbname}"

    def new_database(self) -> str:
        """A fresh empty database; returns its URL."""
        import sqlalchemy as sa

        name = f"t_{uuid.uuid4().hex[:16]}"
        engine = sa.create_engine(self.url(), isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
        finally:
            engine.dispose()
        return self.url(name)


_QUIET = {"capture_output": True, "timeout": 120}


@contextlib.contextmanager
def pg_server(bin_dir: Path) -> Iterator[PgServer]:
    """Start a server with the binaries in ``bin_dir``; stop it and remove its files after."""
    root = Path(tempfile.mkdtemp(prefix="octservo-pg-"))
    as_user: list[str] = []
    user = pwd.getpwuid(os.getuid()).pw_name
    if os.getuid() == 0:  # initdb refuses root: run the server as Debian's postgres user
        pg = pwd.getpwnam("postgres")
        os.chown(root, pg.pw_uid, pg.pw_gid)
        as_user, user = ["runuser", "-u", "postgres", "--"], "postgres"
    data, log = root / "data", root / "server.log"
    port = _free_port()
    run = {"check": True, "capture_output": True, "text": True, "timeout": 120}
    subprocess.run(
        [*as_user, str(bin_dir / "initdb"), "-D", str(data), "-A", "trust", "-U", user,
         "-E", "UTF8", "--no-sync", "--no-locale"],
        **run,
    )  # fmt: skip
    options = " ".join(
        ["-h", "127.0.0.1", "-p", str(port), "-c", "unix_socket_directories=''", *FAST]
    )
    try:
        subprocess.run(
            [*as_user, str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log),
             "-o", options, "-w", "-t", "60", "start"],
            **run,
        )  # fmt: skip
        ctl = [*as_user, str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log)]
        yield PgServer(port=port, user=user, ctl=ctl, options=options)
    finally:
        subprocess.run(
            [*as_user, str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"],
            capture_output=True,
            timeout=60,
            check=False,
        )
        shutil.rmtree(root, ignore_errors=True)
