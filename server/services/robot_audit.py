"""The robot commands' audit: a command that moves is written as intended before it acts (no
motion without a record: refused, ``StorageRefused``, when the database cannot take it), then
its outcome; the emergency stop's is kept on disk first (the stop journal) and written on the
side, so that it never waits for the database."""

from __future__ import annotations

from sqlalchemy.orm import Session

from server.services.context import Context
from server.services.errors import StorageRefused
from server.store import repository as repo
from server.store.faults import storage_fault
from server.store.pending import audit_entry, keep_stop_audit, replay_audit

#: How long the writer retries an audit (a full disk, a locked database) before it gives up
#: (the command has acted; the log keeps it).
AUDIT_RETRY_S = 600.0
#: How long a command refused for its audit asks a client to wait.
AUDIT_RETRY_AFTER_S = 10


def audit_on_the_side(ctx: Context, *, actor: str, action: str, detail: dict[str, object]) -> None:
    """An audit entry that must not wait for (or depend on) the database: on disk when this
    returns (the server's stop journal, else a file of its own; replayed into the audit at
    the next start if the database never takes it), then handed to the store writer, which
    retries and marks it written."""
    entry = audit_entry(
        actor=actor, action=action, target="rig/0", detail=detail, rig_id=ctx.rig.rig_id
    )
    written = keep_stop_audit(ctx.data_dir, entry)

    def write(session: Session) -> None:
        replay_audit(session, entry)

    ctx.writer.submit(
        write,
        what=f"the audit of {action}",
        give_up_after_s=AUDIT_RETRY_S,
        on_written=written,
    )


def record_intent(
    ctx: Context, *, actor: str, action: str, what: str, detail: dict[str, object]
) -> None:
    """Write a robot command to the audit as intended, before it acts: no motion without a
    record. StorageRefused in words (nothing acts) when the database cannot take it."""
    try:
        with ctx.db.session() as s:
            repo.audit(
                s,
                actor=actor,
                action=f"{action}.intended",
                target="rig/0",
                detail=detail,
                rig_id=ctx.rig.rig_id,
            )
    except Exception as exc:
        fault = storage_fault(exc)
        if fault is None:
            raise
        raise StorageRefused(
            f"{what} is refused: it could not be written to the audit first ({fault.summary}), "
            f"and the robot does nothing unrecorded; nothing moved. {fault.advice} (the "
            "emergency stop still works: POST /api/v1/robot/stop)",
            kind="audit-unavailable",
            retry_after_s=AUDIT_RETRY_AFTER_S,
        ) from None


def record_outcome(ctx: Context, *, actor: str, action: str, detail: dict[str, object]) -> None:
    """The outcome of a command whose intent was recorded, written before the answer; if the
    database went away meanwhile, handed to the store writer, which retries (the command has
    acted: its answer does not wait for the database)."""
    rig_id = ctx.rig.rig_id

    def write(session: Session) -> None:
        repo.audit(
            session, actor=actor, action=action, target="rig/0", detail=detail, rig_id=rig_id
        )

    try:
        with ctx.db.session() as s:
            write(s)
    except Exception as exc:
        if storage_fault(exc) is None:
            raise
        ctx.writer.submit(write, what=f"the audit of {action}", give_up_after_s=AUDIT_RETRY_S)


# -- moves ----------------------------------------------------------------------------------
