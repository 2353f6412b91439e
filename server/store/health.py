"""Is the store usable? One sentence saying why not, for ``serve``'s start and ``/readyz``.

Never raises and never names a password: a database URL is shown without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.store.archive import Archive, ArchiveError, open_archive
from server.store.space import check_writable


def safe_url(url: str) -> str:
    """``url`` with its password masked."""
    try:
        return sa.make_url(url).render_as_string(hide_password=True)
    except Exception:
        return "(an unparsable URL)"


def _summary(exc: BaseException) -> str:
    # The driver's first line (psycopg: "connection failed: ... Connection refused").
    orig = getattr(exc, "orig", None) or exc
    text = str(orig).strip().splitlines()
    return (text[0] if text else type(orig).__name__)[:300]


def database_problem(engine: sa.Engine) -> str | None:
    """None when ``SELECT 1`` answers, else why not."""
    try:
        with engine.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
    except Exception as exc:
        return f"the database {safe_url(str(engine.url))} does not answer: {_summary(exc)}"
    return None


#: The folders of the data dir the server writes to (besides its root: the SQLite database):
#: biopsies, job ends and audit entries kept while the database is down, uploaded meshes.
WRITTEN_FOLDERS = ("biopsies", "pending-job-ends", "pending-audit", "meshes")


def folder_problem(data_dir: Path, folder: str) -> str | None:
    """None when ``data_dir/folder`` takes a write (created if missing), else why not, with
    the folder's name relative to the data dir (no server path)."""
    why = check_writable(Path(data_dir) / folder)
    return None if why is None else f"its {folder}/ folder is not writable ({why})"


def store_problem(data_dir: Path, archive: Archive | None) -> str | None:
    """None when the data dir, every folder of it the server writes to, and the archive if
    any take a write; else why not."""
    why = check_writable(Path(data_dir))
    if why is not None:
        return f"the data dir is not writable ({why})"
    for folder in WRITTEN_FOLDERS:
        why = folder_problem(data_dir, folder)
        if why is not None:
            return f"the data dir is not writable: {why}"
    if archive is not None:
        why = archive.probe()
        if why is not None:
            return f"the store {archive.url} cannot be written ({why})"
    return None


def lab_problem(*, database_url: str | None, store_url: str | None) -> str | None:
    """Before ``serve`` starts: a database URL that does not answer or a store URL that
    cannot be written, in one sentence that says what to fix."""
    if database_url:
        try:
            engine = sa.create_engine(database_url, pool_pre_ping=True)
        except Exception as exc:
            return f"--database-url {safe_url(database_url)} is not usable: {_summary(exc)}"
        try:
            why = database_problem(engine)
        finally:
            engine.dispose()
        if why is not None:
            return f"{why}; check --database-url (or OCTSERVO_DATABASE_URL)"
    if store_url:
        try:
            archive: Any = open_archive(store_url)
        except ArchiveError as exc:
            return str(exc)
        why = archive.probe()
        if why is not None:
            return (
                f"the store {store_url} cannot be written ({why}); check --store-url "
                "(or OCTSERVO_STORE_URL) and the AWS_* credentials and endpoint"
            )
    return None
