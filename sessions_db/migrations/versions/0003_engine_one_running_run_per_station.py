"""one running run per station: a partial unique index on session_runs(station) where status = 'running'

Revision ID: 0003_engine
Revises: 0002
Create Date: 2026-12-18

Two servers on one PostgreSQL database could both start a run on the same station: ``runs.start_run``
checks for a running run, then inserts, and two checks can pass before either insert commits. The index
makes a second running run on a station impossible in the database itself: the second insert waits for
the first transaction and then fails as a unique violation, which ``start_run`` answers as a conflict.
SQLite (3.8+) supports partial indexes too, with the same ``WHERE``.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003_engine"
down_revision = "0002"
branch_labels = None
depends_on = None

INDEX = "ux_session_runs_station_running"
WHERE = sa.text("status = 'running'")


def upgrade() -> None:
    op.create_index(
        INDEX,
        "session_runs",
        ["station"],
        unique=True,
        sqlite_where=WHERE,
        postgresql_where=WHERE,
    )


def downgrade() -> None:
    op.drop_index(INDEX, table_name="session_runs")
