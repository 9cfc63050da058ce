"""log-in throttle shared by the stations of one database; a run's expected sample count

Revision ID: 0003_api
Revises: 0003_web
Create Date: 2026-12-18

``login_throttle``: failed log-ins per client address and per user name + client address, with the time
before which the next try is refused (growing delays, no hard lock-out). Not a clinical record: it is not
counted by ``record_generation``.

``session_runs.samples_expected``: the samples the loop recorded for a run (its periods), so that a run
whose telemetry was not all stored shows the loss. The column is counted by ``record_generation``: the
``session_runs`` update trigger is recreated with it.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003_api"
down_revision = "0003_web"
branch_labels = None
depends_on = None

# Frozen here (migration 0002's list, plus this migration's column).
SESSION_RUN_COLUMNS_0002 = (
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
SESSION_RUN_COLUMNS = (*SESSION_RUN_COLUMNS_0002, "samples_expected")
TRIGGER = "record_generation_session_runs_update"
BUMP = "BEGIN UPDATE record_generation SET n = n + 1; END"


def _trigger(columns: tuple[str, ...]) -> str:
    return (
        f"CREATE TRIGGER {TRIGGER} AFTER UPDATE OF {', '.join(columns)} ON session_runs FOR EACH ROW {BUMP}"
    )


def upgrade() -> None:
    op.create_table(
        "login_throttle",
        sa.Column("key", sa.String(length=128), nullable=False),
        sa.Column("failures", sa.Integer(), nullable=False),
        sa.Column("last_failed_at", sa.DateTime(), nullable=False),
        sa.Column("blocked_until", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("key"),
    )
    op.add_column("session_runs", sa.Column("samples_expected", sa.Integer(), nullable=True))
    if op.get_bind().dialect.name == "sqlite":
        op.execute(f"DROP TRIGGER IF EXISTS {TRIGGER}")
        op.execute(_trigger(SESSION_RUN_COLUMNS))


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        # a plain DROP COLUMN (SQLite 3.35+): a batch copy of the table would drop its other triggers
        op.execute(f"DROP TRIGGER IF EXISTS {TRIGGER}")
        op.execute("ALTER TABLE session_runs DROP COLUMN samples_expected")
        op.execute(_trigger(SESSION_RUN_COLUMNS_0002))
    else:
        op.drop_column("session_runs", "samples_expected")
    op.drop_table("login_throttle")
