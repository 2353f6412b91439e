"""Marked sites: discs a pathologist marks on a reference biopsy's en-face view (issue 23).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-24

A new table, deleted with its biopsy (ON DELETE CASCADE), and a job's estimated TRE at the
site it names (``servo_job.site_tre_estimate_um``, none for older jobs). Self-contained,
like 0001: a frozen snapshot of the table.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | Sequence[str] | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "site",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("biopsy_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=False),
        sa.Column("center_x_mm", sa.Double(), nullable=False),
        sa.Column("center_y_mm", sa.Double(), nullable=False),
        sa.Column("radius_mm", sa.Double(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.ForeignKeyConstraint(
            ["biopsy_id"], ["biopsy.id"], name="fk_site_biopsy_id_biopsy", ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_site"),
    )
    op.create_index("ix_site_biopsy_id", "site", ["biopsy_id"])
    # Plain ADD COLUMN, not a batch (a rebuild of servo_job cascades to its trace: 0007).
    op.add_column("servo_job", sa.Column("site_tre_estimate_um", sa.Double(), nullable=True))


def downgrade() -> None:
    op.drop_column("servo_job", "site_tre_estimate_um")
    op.drop_index("ix_site_biopsy_id", table_name="site")
    op.drop_table("site")
