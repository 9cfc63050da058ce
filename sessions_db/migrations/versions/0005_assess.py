"""assessments: robot assessments of a patient, in versions

Revision ID: 0005_assess
Revises: 0004_calib
Create Date: 2026-12-18

``assessments``: one row per robot assessment of a patient (version 1, 2, ... per patient), of a kind
(``prom``, ``stretch``), from the assessment run it came from (a ``session_runs`` row of kind
"assessment": the column is a plain string, no change there), with its settings and findings (JSON) and
whether it is usable. Counted by ``record_generation``.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005_assess"
down_revision = "0004_calib"
branch_labels = None
depends_on = None

BUMP = "BEGIN UPDATE record_generation SET n = n + 1; END"


def _trigger(table: str, event: str) -> tuple[str, str]:
    name = f"record_generation_{table}_{event.lower()}"
    return name, f"CREATE TRIGGER {name} AFTER {event} ON {table} FOR EACH ROW {BUMP}"


def upgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    op.create_table(
        "assessments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("station", sa.String(length=32), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("settings", sa.JSON(), nullable=False),
        sa.Column("findings", sa.JSON(), nullable=False),
        sa.Column("notes", sa.JSON(), nullable=False),
        sa.Column("usable", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.String(length=300), nullable=False),
        sa.ForeignKeyConstraint(["created_by"], ["clinicians.id"]),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"]),
        sa.ForeignKeyConstraint(["run_id"], ["session_runs.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("patient_id", "version", name="uq_assessments_patient_version"),
        sa.UniqueConstraint("run_id"),
    )
    op.create_index("ix_assessments_patient_id", "assessments", ["patient_id"], unique=False)
    if sqlite:
        for event in ("INSERT", "UPDATE", "DELETE"):
            op.execute(_trigger("assessments", event)[1])


def downgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    if sqlite:
        for event in ("INSERT", "UPDATE", "DELETE"):
            op.execute(f"DROP TRIGGER IF EXISTS {_trigger('assessments', event)[0]}")
    op.drop_index("ix_assessments_patient_id", table_name="assessments")
    op.drop_table("assessments")
    # the assessment runs stay (with their telemetry): 0004_calib's session_runs holds any kind
