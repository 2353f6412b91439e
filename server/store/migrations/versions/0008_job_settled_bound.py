"""A job's ``settled`` state and its end's 95 % bound (issue 23, point 2).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-24

``settled``: a run that stopped at its estimate's noise floor above the requested tolerance,
with a 95 % bound on how close the sample is (``server/servo/settle.py``). ``bound``: every
ended job's final error estimate and that bound (``EndBound.to_json``); existing jobs get
none. The state is a non-native enum on both backends (VARCHAR plus the CHECK
``ck_servo_job_job_state``, migration 0001), so no ``ALTER TYPE``: on PostgreSQL the CHECK is
dropped and made again; on SQLite, where a CHECK cannot be altered and a table rebuild would
cascade to every trace row (ON DELETE CASCADE, foreign keys on), the table's stored SQL is
edited in place: SQLite's documented way to loosen a CHECK ("ALTER TABLE", section 7, with
``writable_schema``), safe because no stored row changes its meaning. The downgrade makes
``settled`` jobs ``failed`` (their reason kept) before it tightens the CHECK again.
Self-contained, like 0001: a frozen snapshot of the states.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | Sequence[str] | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_CHECK = "ck_servo_job_job_state"
_OLD = ("queued", "running", "converged", "failed", "stopped", "interrupted")
_NEW = (*_OLD, "settled")


def _in_list(states: Sequence[str]) -> str:
    return ", ".join(f"'{s}'" for s in states)


def _set_states(old: Sequence[str], new: Sequence[str]) -> None:
    """The state CHECK from ``old``'s list to ``new``'s."""
    bind = op.get_bind()
    if bind.dialect.name != "sqlite":
        op.drop_constraint(op.f(_CHECK), "servo_job", type_="check")
        op.create_check_constraint(op.f(_CHECK), "servo_job", f"state IN ({_in_list(new)})")
        return
    sql = bind.exec_driver_sql(
        "SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'servo_job'"
    ).scalar_one()
    before, after = f"IN ({_in_list(old)})", f"IN ({_in_list(new)})"
    if sql.count(before) != 1:
        raise RuntimeError(f"servo_job's state CHECK is not the expected one: {sql}")
    version = int(bind.exec_driver_sql("PRAGMA schema_version").scalar_one())
    bind.exec_driver_sql("PRAGMA writable_schema = ON")
    try:
        bind.exec_driver_sql(
            "UPDATE sqlite_master SET sql = ? WHERE type = 'table' AND name = 'servo_job'",
            (sql.replace(before, after),),
        )
        # A new schema version: every connection reads the table's SQL again.
        bind.exec_driver_sql(f"PRAGMA schema_version = {version + 1}")
    finally:
        bind.exec_driver_sql("PRAGMA writable_schema = OFF")


def upgrade() -> None:
    # Plain ADD COLUMN, never a batch rebuild (see 0006).
    op.add_column("servo_job", sa.Column("bound", sa.JSON(none_as_null=True), nullable=True))
    _set_states(_OLD, _NEW)


def downgrade() -> None:
    op.execute(sa.text("UPDATE servo_job SET state = 'failed' WHERE state = 'settled'"))
    _set_states(_NEW, _OLD)
    op.drop_column("servo_job", "bound")
