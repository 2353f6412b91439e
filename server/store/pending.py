"""What the database could not record yet, kept in small files beside it: job ends, and
audit entries that must not wait for the database (an emergency stop's).

Audit entries: an emergency stop acts whatever the database does, so its audit entry is
kept on disk first (``keep_stop_audit``: a slot of the server's stop journal,
``server.store.stop_journal``, else a file of its own), then handed to the store writer
(which marks the slot or removes the file once the database has it); the next start replays
whatever is left (``replay_pending_audits``), each once: an entry already in the audit (same
time, actor and action) is not added again.

Job ends:

When a job ends while the store cannot be written (a full disk, a read-only database), the
runner keeps retrying the database and also writes the end here (on a full disk through the
reserve). Once the database has it, the file goes. If the process stops first, the next
start gives the job this end instead of ``interrupted`` (``db.mark_interrupted_jobs``), so
its recorded state is true after the fact.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.core.files import atomic_write_bytes
from server.core.jsonable import to_jsonable
from server.store.audit import add_audit, commit
from server.store.models import AuditEvent, utcnow
from server.store.stop_journal import JOURNAL_GLOB, claimed, journal_for, read_journal
from server.store.stop_journal import KEPT as SLOT_KEPT

log = logging.getLogger("octservo.store")

PENDING_DIR = "pending-job-ends"
AUDIT_DIR = "pending-audit"


def _path(data_dir: Path, job_id: int) -> Path:
    return Path(data_dir) / PENDING_DIR / f"job-{int(job_id)}.json"


def save_pending_end(data_dir: Path, job_id: int, end: Mapping[str, Any]) -> None:
    """Keep ``end`` (state, reason, iteration, error, ended_at ISO) of job ``job_id``."""
    atomic_write_bytes(_path(data_dir, job_id), json.dumps(dict(end)).encode(), overwrite=True)


def forget_pending_end(data_dir: Path, job_id: int) -> None:
    path = _path(data_dir, job_id)
    try:
        path.unlink(missing_ok=True)
    except OSError:
        log.warning("could not remove the pending end of job %s", job_id, exc_info=True)


def pending_ends(data_dir: Path) -> dict[int, dict[str, Any]]:
    """Every kept end, by job id (unreadable files are skipped and logged)."""
    root = Path(data_dir) / PENDING_DIR
    ends: dict[int, dict[str, Any]] = {}
    for path in sorted(root.glob("job-*.json")) if root.is_dir() else ():
        try:
            ends[int(path.stem.removeprefix("job-"))] = json.loads(path.read_text())
        except (OSError, ValueError):
            log.warning("skipping the unreadable pending job end %s", path.name)
    return ends


def audit_entry(
    *, actor: str, action: str, target: str, detail: Mapping[str, Any], rig_id: str | None
) -> dict[str, Any]:
    """An audit entry as a JSON object, stamped now."""
    return {
        "at": utcnow().isoformat(),
        "actor": actor,
        "action": action,
        "target": target,
        "detail": to_jsonable(dict(detail)),
        "rig_id": rig_id,
    }


def keep_audit_locally(data_dir: Path, entry: Mapping[str, Any]) -> Path | None:
    """Write ``entry`` to its own file under the data dir; the file, or None when it could
    not be written (logged: the store writer still has the entry)."""
    path = Path(data_dir) / AUDIT_DIR / f"audit-{uuid.uuid4().hex}.json"
    try:
        atomic_write_bytes(path, json.dumps(dict(entry)).encode())
    except OSError:
        log.error("could not keep the audit entry %s locally", entry.get("action"), exc_info=True)
        return None
    return path


def keep_stop_audit(data_dir: Path, entry: Mapping[str, Any]) -> Callable[[], None] | None:
    """``entry`` on disk when this returns: in ``data_dir``'s stop journal where its server
    attached one (one write), else in a file of its own; what to call once the database has
    it, or None when it could not be kept (logged: the store writer still has the entry)."""
    journal = journal_for(data_dir)
    if journal is not None:
        try:
            slot = journal.keep(entry)
        except OSError:
            log.error("could not keep the audit entry %s", entry.get("action"), exc_info=True)
            slot = None
        if slot is not None:
            return lambda: journal.written(slot)
    kept = keep_audit_locally(data_dir, entry)
    return None if kept is None else lambda: forget_local_audit(kept)


def kept_audits(data_dir: Path) -> int:
    """How many kept audit entries the database does not have yet (files and journal slots)."""
    root = Path(data_dir) / AUDIT_DIR
    if not root.is_dir():
        return 0
    n = len(list(root.glob("audit-*.json")))
    for path in root.glob(JOURNAL_GLOB):
        n += sum(1 for state, _ in read_journal(path) if state == SLOT_KEPT)
    return n


def forget_local_audit(path: Path) -> None:
    try:
        Path(path).unlink(missing_ok=True)
    except OSError:
        log.warning("could not remove the kept audit entry %s", Path(path).name, exc_info=True)


def replay_audit(session: Session, entry: Mapping[str, Any]) -> bool:
    """Add ``entry`` to the audit with its own time, unless it is there already (a writer
    that wrote it before the process stopped); commits. Whether it was added."""
    at = dt.datetime.fromisoformat(str(entry["at"]))
    found = session.scalar(
        sa.select(AuditEvent.id).where(
            AuditEvent.at == at,
            AuditEvent.actor == entry["actor"],
            AuditEvent.action == entry["action"],
        )
    )
    if found is not None:
        return False
    add_audit(
        session,
        actor=str(entry["actor"]),
        action=str(entry["action"]),
        target=str(entry["target"]),
        detail=entry.get("detail") or {},
        rig_id=entry.get("rig_id"),
        at=at,
    )
    commit(session)
    return True


def replay_pending_audits(session: Session, data_dir: Path) -> int:
    """Write every kept audit entry to the audit (each once) and remove its file; how many
    were added. Unreadable files are skipped and logged."""
    root = Path(data_dir) / AUDIT_DIR
    added = 0
    for path in sorted(root.glob("audit-*.json")) if root.is_dir() else ():
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError):
            log.warning("skipping the unreadable kept audit entry %s", path.name)
            continue
        added += replay_audit(session, entry)
        forget_local_audit(path)
    for path in sorted(root.glob(JOURNAL_GLOB)) if root.is_dir() else ():
        with claimed(path) as mine:
            if not mine:  # a live server's (the same data dir): its writer has them
                continue
            try:
                slots = list(read_journal(path))
            except OSError:
                log.warning("skipping the unreadable stop journal %s", path.name)
                continue
            added += sum(replay_audit(session, e) for state, e in slots if state == SLOT_KEPT)
            forget_local_audit(path)
    return added
