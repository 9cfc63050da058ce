"""session notes and therapy goals with goal attainment scaling

Revision ID: 0003_web
Revises: 0003_engine
Create Date: 2026-12-18

The therapist's note of a session (pain and fatigue 0-10, a comment), therapy goals with their five
attainment levels (-2 … +2) and weight, and the goals' ratings over time. The three tables count in the
record generation (migration 0002) like every clinical table.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003_web"
down_revision = "0003_engine"
branch_labels = None
depends_on = None

TABLES = ("session_notes", "therapy_goals", "goal_ratings")
BUMP = "BEGIN UPDATE record_generation SET n = n + 1; END"


def _triggers() -> list[tuple[str, str]]:
    out = []
    for table in TABLES:
        for event in ("INSERT", "UPDATE", "DELETE"):
            name = f"record_generation_{table}_{event.lower()}"
            out.append((name, f"CREATE TRIGGER {name} AFTER {event} ON {table} FOR EACH ROW {BUMP}"))
    return out


def upgrade() -> None:
    op.create_table(
        "session_notes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("clinician_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.Column("pain", sa.Integer(), nullable=True),
        sa.Column("fatigue", sa.Integer(), nullable=True),
        sa.Column("comment", sa.Text(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("pain IS NULL OR (pain >= 0 AND pain <= 10)", name="ck_session_notes_pain"),
        sa.CheckConstraint(
            "fatigue IS NULL OR (fatigue >= 0 AND fatigue <= 10)", name="ck_session_notes_fatigue"
        ),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"]),
        sa.ForeignKeyConstraint(["run_id"], ["session_runs.id"]),
        sa.ForeignKeyConstraint(["clinician_id"], ["clinicians.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_session_notes_patient_at", "session_notes", ["patient_id", "at"])
    op.create_table(
        "therapy_goals",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.Integer(), nullable=False),
        sa.Column("clinician_id", sa.Integer(), nullable=False),
        sa.Column("title", sa.String(length=200), nullable=False),
        sa.Column("levels", sa.JSON(), nullable=False),
        sa.Column("weight", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("weight >= 1 AND weight <= 10", name="ck_therapy_goals_weight"),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"]),
        sa.ForeignKeyConstraint(["clinician_id"], ["clinicians.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_therapy_goals_patient", "therapy_goals", ["patient_id"])
    op.create_table(
        "goal_ratings",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("goal_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("clinician_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.Column("score", sa.Integer(), nullable=False),
        sa.Column("comment", sa.Text(), nullable=False),
        sa.CheckConstraint("score >= -2 AND score <= 2", name="ck_goal_ratings_score"),
        sa.ForeignKeyConstraint(["goal_id"], ["therapy_goals.id"]),
        sa.ForeignKeyConstraint(["run_id"], ["session_runs.id"]),
        sa.ForeignKeyConstraint(["clinician_id"], ["clinicians.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_goal_ratings_goal_at", "goal_ratings", ["goal_id", "at"])
    if op.get_bind().dialect.name == "sqlite":
        for _name, create in _triggers():
            op.execute(create)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        for name, _create in _triggers():
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    op.drop_index("ix_goal_ratings_goal_at", table_name="goal_ratings")
    op.drop_table("goal_ratings")
    op.drop_index("ix_therapy_goals_patient", table_name="therapy_goals")
    op.drop_table("therapy_goals")
    op.drop_index("ix_session_notes_patient_at", table_name="session_notes")
    op.drop_table("session_notes")
