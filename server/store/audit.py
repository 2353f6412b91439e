"""The audit trail (who did what, when) and the unit-of-work helpers the store's write
functions share: each one records its audit event and commits in the same transaction."""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.core.jsonable import to_jsonable
from server.store.models import AuditEvent, utcnow

MAX_PAGE = 1000


def commit(session: Session) -> None:
    """Commit, rolling back on failure so the session stays usable."""
    try:
        session.commit()
    except BaseException:
        session.rollback()
        raise


def flush(session: Session) -> None:
    """Flush (to get ids, or to surface a constraint error now), rolling back on failure."""
    try:
        session.flush()
    except BaseException:
        session.rollback()
        raise


def page(offset: int, limit: int) -> tuple[int, int]:
    if offset < 0 or not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"offset must be >= 0 and limit in 1..{MAX_PAGE}")
    return offset, limit


def add_audit(
    session: Session,
    *,
    actor: str,
    action: str,
    target: str,
    detail: Any = None,
    rig_id: str | None = None,
    at: dt.datetime | None = None,
) -> AuditEvent:
    """Add an audit event to the current transaction (committed with the change it records);
    ``rig_id``: the rig it happened on, when it happened on one; ``at``: when (now unless
    given: an entry kept locally and written later keeps its own time)."""
    event = AuditEvent(
        at=utcnow() if at is None else at,
        actor=actor,
        action=action,
        target=target,
        detail=to_jsonable(detail or {}),
        rig_id=rig_id,
    )
    session.add(event)
    return event


def insert_audited(
    session: Session,
    row: Any,
    *,
    actor: str,
    action: str,
    kind: str,
    detail: Any = None,
    rig_id: str | None = None,
) -> Any:
    """Insert ``row``, record ``actor`` doing ``action`` on ``<kind>/<its new id>`` and commit,
    all in one transaction. Returns the row."""
    session.add(row)
    flush(session)
    add_audit(
        session,
        actor=actor,
        action=action,
        target=f"{kind}/{row.id}",
        detail=detail,
        rig_id=rig_id,
    )
    commit(session)
    return row


def audit(
    session: Session,
    *,
    actor: str,
    action: str,
    target: str,
    detail: Mapping[str, Any] | None = None,
    rig_id: str | None = None,
) -> AuditEvent:
    """Record that ``actor`` (a token name or role, never a secret) did ``action`` on
    ``target`` (e.g. ``"robot.stop"`` on ``"rig/0"``), on the rig ``rig_id`` if any. Commits."""
    event = add_audit(
        session, actor=actor, action=action, target=target, detail=detail, rig_id=rig_id
    )
    commit(session)
    return event


def list_audit(
    session: Session, *, target: str | None = None, offset: int = 0, limit: int = 100
) -> list[AuditEvent]:
    """Audit events, newest first, optionally for one target."""
    offset, limit = page(offset, limit)
    q = sa.select(AuditEvent).order_by(AuditEvent.id.desc()).offset(offset).limit(limit)
    if target is not None:
        q = q.where(AuditEvent.target == target)
    return list(session.scalars(q))
