"""record generation: a counter that moves on every change to a clinical record

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16

The hot-read cache (backend/api/read_cache.py) keeps a read while the records behind it are unchanged.
SQLite's ``PRAGMA data_version`` moves on every commit, and the telemetry writer commits every second,
so it cannot tell a new patient note from one more second of telemetry. These triggers count changes
to every table except the full-rate telemetry (``telemetry_chunks``), the logins (``auth_sessions``,
whose ``last_seen_at`` moves with use), the audit log (no cached read shows it; every change it records
is counted in its own table, and a login appends to it) and a run's running sample count
(``session_runs.samples``, the only column the telemetry writer changes). They fire for every connection and process that writes the
file, so a change by an admin tool or a restore moves the count as one through the API does.

SQLite only: on PostgreSQL nothing is cached (other stations commit without telling this one), and the
table stays at 0.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

# Frozen here, as every migration is: a later migration that adds a table or a session_runs column adds
# its triggers (tests/sessions_db/test_record_generation.py checks the schema against the models).
COUNTED_TABLES = (
    "clinicians",
    "patients",
    "plans",
    "plan_versions",
    "scheduled_sessions",
    "block_metrics",
    "safety_events",
)
SESSION_RUN_COLUMNS = (  # every column but ``samples``
    "id",
    "scheduled_session_id",
    "patient_id",
    "plan_version_id",
    "station",
    "status",
    "started_at",
    "ended_at",
    "started_by",
    "timing_summary",
    "fault_record",
    "cmac_weights",
    "range_min_deg",
    "range_max_deg",
    "rmse_deg",
    "steady_state_error_deg",
    "assistance_share",
    "peak_pressure_bar",
)
BUMP = "BEGIN UPDATE record_generation SET n = n + 1; END"


def _triggers() -> list[tuple[str, str]]:
    """(name, CREATE TRIGGER statement) of every counting trigger."""
    out = []
    for table in (*COUNTED_TABLES, "session_runs"):
        for event in ("INSERT", "UPDATE", "DELETE"):
            name = f"record_generation_{table}_{event.lower()}"
            on = event
            if table == "session_runs" and event == "UPDATE":
                on = "UPDATE OF " + ", ".join(SESSION_RUN_COLUMNS)
            out.append((name, f"CREATE TRIGGER {name} AFTER {on} ON {table} FOR EACH ROW {BUMP}"))
    return out


def upgrade() -> None:
    op.create_table(
        "record_generation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("n", sa.Integer(), nullable=False),
        sa.CheckConstraint("id = 1", name="ck_record_generation_one_row"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.execute("INSERT INTO record_generation (id, n) VALUES (1, 0)")
    if op.get_bind().dialect.name == "sqlite":
        for _name, create in _triggers():
            op.execute(create)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        for name, _create in _triggers():
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    op.drop_table("record_generation")
