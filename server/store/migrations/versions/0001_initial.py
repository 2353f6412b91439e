"""Initial schema: patients, samples, biopsies, servo jobs and their traces, audit, tokens.

Revision ID: 0001
Revises:
Create Date: 2026-12-13

Self-contained on purpose (no imports from ``server.store.models``): a migration is a frozen
snapshot of the schema at its revision.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _utc() -> sa.DateTime:
    return sa.DateTime(timezone=True)


def _json() -> sa.JSON:
    return sa.JSON(none_as_null=True)


def _enum(table: str, name: str, *values: str) -> sa.Enum:
    # Non-native enum: VARCHAR(16) plus a CHECK named as the models' naming convention does
    # (op.f: the name is final, whatever convention the environment's metadata has).
    return sa.Enum(
        *values,
        name=op.f(f"ck_{table}_{name}"),
        native_enum=False,
        create_constraint=True,
        length=16,
    )


def upgrade() -> None:
    op.create_table(
        "patient",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("external_id", sa.String(length=128), nullable=False),
        sa.Column("created_at", _utc(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_patient"),
        sa.UniqueConstraint("external_id", name="uq_patient_external_id"),
    )
    op.create_table(
        "sample",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=100), nullable=False),
        sa.Column("segmentation_params", _json(), nullable=False),
        sa.Column("created_at", _utc(), nullable=False),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name="fk_sample_patient_id_patient"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_sample"),
    )
    op.create_index("ix_sample_patient_id", "sample", ["patient_id"])
    op.create_table(
        "biopsy",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sample_id", sa.Integer(), nullable=False),
        sa.Column("role", _enum("biopsy", "biopsy_role", "reference", "follow-up"), nullable=False),
        sa.Column("reference_biopsy_id", sa.Integer(), nullable=True),
        sa.Column("acquired_at", _utc(), nullable=False),
        sa.Column("acquired_by", sa.String(length=100), nullable=False),
        sa.Column("device_settings", _json(), nullable=False),
        sa.Column("volume_path", sa.String(length=500), nullable=False),
        sa.Column("volume_sha256", sa.String(length=64), nullable=False),
        sa.Column("cloud_path", sa.String(length=500), nullable=False),
        sa.Column("cloud_sha256", sa.String(length=64), nullable=False),
        sa.Column("t_oct_sample", _json(), nullable=False),
        sa.Column("robot_q", _json(), nullable=False),
        sa.Column("quality", _json(), nullable=False),
        sa.Column("n_points", sa.Integer(), nullable=False),
        sa.Column("created_at", _utc(), nullable=False),
        sa.ForeignKeyConstraint(
            ["reference_biopsy_id"], ["biopsy.id"], name="fk_biopsy_reference_biopsy_id_biopsy"
        ),
        sa.ForeignKeyConstraint(["sample_id"], ["sample.id"], name="fk_biopsy_sample_id_sample"),
        sa.PrimaryKeyConstraint("id", name="pk_biopsy"),
    )
    op.create_index("ix_biopsy_reference_biopsy_id", "biopsy", ["reference_biopsy_id"])
    op.create_index("ix_biopsy_sample_id", "biopsy", ["sample_id"])
    op.create_table(
        "servo_job",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("reference_biopsy_id", sa.Integer(), nullable=False),
        sa.Column("params", _json(), nullable=False),
        sa.Column(
            "state",
            _enum(
                "servo_job",
                "job_state",
                *("queued", "running", "converged", "failed", "stopped", "interrupted"),
            ),
            nullable=False,
        ),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("iteration", sa.Integer(), nullable=False),
        sa.Column("error", _json(), nullable=True),
        sa.Column("created_at", _utc(), nullable=False),
        sa.Column("started_at", _utc(), nullable=True),
        sa.Column("ended_at", _utc(), nullable=True),
        sa.Column("followup_biopsy_id", sa.Integer(), nullable=True),
        sa.Column("created_by", sa.String(length=100), nullable=False),
        sa.ForeignKeyConstraint(
            ["followup_biopsy_id"], ["biopsy.id"], name="fk_servo_job_followup_biopsy_id_biopsy"
        ),
        sa.ForeignKeyConstraint(
            ["reference_biopsy_id"], ["biopsy.id"], name="fk_servo_job_reference_biopsy_id_biopsy"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_servo_job"),
    )
    op.create_index("ix_servo_job_reference_biopsy_id", "servo_job", ["reference_biopsy_id"])
    op.create_index("ix_servo_job_state", "servo_job", ["state"])
    op.create_table(
        "trace_row",
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("iteration", sa.Integer(), nullable=False),
        sa.Column("time_s", sa.Double(), nullable=False),
        sa.Column("t_oct_sample", _json(), nullable=False),
        sa.Column("error", _json(), nullable=False),
        sa.Column("v_c", _json(), nullable=False),
        sa.Column("robot_q", _json(), nullable=False),
        sa.Column("n_points", sa.Integer(), nullable=False),
        sa.Column("timings", _json(), nullable=False),
        sa.Column("extra", _json(), nullable=False),
        sa.ForeignKeyConstraint(
            ["job_id"], ["servo_job.id"], name="fk_trace_row_job_id_servo_job", ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("job_id", "iteration", name="pk_trace_row"),
    )
    op.create_table(
        "audit_event",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("at", _utc(), nullable=False),
        sa.Column("actor", sa.String(length=100), nullable=False),
        sa.Column("action", sa.String(length=64), nullable=False),
        sa.Column("target", sa.String(length=200), nullable=False),
        sa.Column("detail", _json(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_audit_event"),
    )
    op.create_index("ix_audit_event_at", "audit_event", ["at"])
    op.create_index("ix_audit_event_target", "audit_event", ["target"])
    op.create_table(
        "api_token",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column(
            "role",
            _enum("api_token", "token_role", "admin", "operator", "lims", "viewer"),
            nullable=False,
        ),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", _utc(), nullable=False),
        sa.Column("revoked_at", _utc(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_api_token"),
        sa.UniqueConstraint("token_hash", name="uq_api_token_token_hash"),
    )


def downgrade() -> None:
    for table in (
        "api_token",
        "audit_event",
        "trace_row",
        "servo_job",
        "biopsy",
        "sample",
        "patient",
    ):
        op.drop_table(table)
