"""calibrations: the arm calibrated for a patient, in versions; a run's kind

Revision ID: 0004_calib
Revises: 0003_api
Create Date: 2026-12-18

``calibrations``: one row per calibration of the arm for a patient (version 1, 2, ... per patient), from
the calibration run it came from, with its estimates (JSON) and whether the sessions may use it. Counted
by ``record_generation``.

``session_runs``: ``kind`` ("therapy", "calibration"), ``calibration_note`` (JSON: what a calibration
run gave, or which calibration a session used and how it compared), and ``plan_version_id`` may be NULL
(a calibration run plays no plan). SQLite cannot relax NOT NULL in place: the table is copied (with the
foreign keys off and checked before the commit, ``sessions_db.db.upgrade``), its partial unique index and
counting triggers made again.
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0004_calib"
down_revision = "0003_api"
branch_labels = None
depends_on = None

# Frozen here (migration 0003_api's list, plus this migration's columns).
SESSION_RUN_COLUMNS_0003 = (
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
    "samples_expected",
)
SESSION_RUN_COLUMNS = (*SESSION_RUN_COLUMNS_0003, "kind", "calibration_note")
BUMP = "BEGIN UPDATE record_generation SET n = n + 1; END"
RUNNING_INDEX = "ux_session_runs_station_running"


def _session_runs_table(with_calibration: bool) -> sa.Table:
    """session_runs as migration 0003_api left it (``with_calibration``: as this migration leaves it), for
    the SQLite copy without reflecting the table (``alembic upgrade head --sql`` has no database)."""
    cols: list[sa.Column[Any]] = [
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column(
            "scheduled_session_id", sa.Integer(), sa.ForeignKey("scheduled_sessions.id"), nullable=True
        ),
        sa.Column("patient_id", sa.Integer(), sa.ForeignKey("patients.id"), nullable=False),
        sa.Column(
            "plan_version_id", sa.Integer(), sa.ForeignKey("plan_versions.id"), nullable=with_calibration
        ),
        sa.Column("station", sa.String(length=32), nullable=False),
        sa.Column("status", sa.String(length=24), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.Column("started_by", sa.Integer(), sa.ForeignKey("clinicians.id"), nullable=True),
        sa.Column("timing_summary", sa.JSON(), nullable=True),
        sa.Column("fault_record", sa.JSON(), nullable=True),
        sa.Column("cmac_weights", sa.LargeBinary(), nullable=True),
        sa.Column("samples", sa.Integer(), nullable=False),
        sa.Column("range_min_deg", sa.Float(), nullable=True),
        sa.Column("range_max_deg", sa.Float(), nullable=True),
        sa.Column("rmse_deg", sa.Float(), nullable=True),
        sa.Column("steady_state_error_deg", sa.Float(), nullable=True),
        sa.Column("assistance_share", sa.Float(), nullable=True),
        sa.Column("peak_pressure_bar", sa.Float(), nullable=True),
        sa.Column("samples_expected", sa.Integer(), nullable=True),
    ]
    if with_calibration:
        cols += [
            sa.Column("kind", sa.String(length=16), nullable=False, server_default="therapy"),
            sa.Column("calibration_note", sa.JSON(), nullable=True),
        ]
    return sa.Table(
        "session_runs",
        sa.MetaData(),
        *cols,
        sa.UniqueConstraint("scheduled_session_id"),
        sa.Index("ix_session_runs_patient_id", "patient_id"),
    )


def _trigger(table: str, event: str, columns: tuple[str, ...] | None = None) -> tuple[str, str]:
    name = f"record_generation_{table}_{event.lower()}"
    on = event if columns is None else "UPDATE OF " + ", ".join(columns)
    return name, f"CREATE TRIGGER {name} AFTER {on} ON {table} FOR EACH ROW {BUMP}"


def _session_run_triggers(columns: tuple[str, ...]) -> list[tuple[str, str]]:
    return [
        _trigger("session_runs", "INSERT"),
        _trigger("session_runs", "UPDATE", columns),
        _trigger("session_runs", "DELETE"),
    ]


def _rebuild_session_runs(sqlite: bool, columns: tuple[str, ...], change: object, before: sa.Table) -> None:
    """Apply ``change(batch_op)`` to session_runs; on SQLite, a copy of the table with its partial unique
    index and counting triggers made again."""
    if sqlite:
        for name, _sql in _session_run_triggers(columns):
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
        op.drop_index(RUNNING_INDEX, table_name="session_runs")
    with op.batch_alter_table(
        "session_runs", recreate="always" if sqlite else "auto", copy_from=before if sqlite else None
    ) as batch_op:
        change(batch_op)  # type: ignore[operator]
    if sqlite:
        op.create_index(
            RUNNING_INDEX,
            "session_runs",
            ["station"],
            unique=True,
            sqlite_where=sa.text("status = 'running'"),
        )


def upgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    op.create_table(
        "calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("patient_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("station", sa.String(length=32), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("estimates", sa.JSON(), nullable=False),
        sa.Column("usable", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.String(length=300), nullable=False),
        sa.ForeignKeyConstraint(["created_by"], ["clinicians.id"]),
        sa.ForeignKeyConstraint(["patient_id"], ["patients.id"]),
        sa.ForeignKeyConstraint(["run_id"], ["session_runs.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("patient_id", "version", name="uq_calibrations_patient_version"),
        sa.UniqueConstraint("run_id"),
    )
    op.create_index("ix_calibrations_patient_id", "calibrations", ["patient_id"], unique=False)

    def change(batch_op: object) -> None:
        batch_op.alter_column("plan_version_id", existing_type=sa.Integer(), nullable=True)  # type: ignore[attr-defined]
        batch_op.add_column(  # type: ignore[attr-defined]
            sa.Column("kind", sa.String(length=16), nullable=False, server_default="therapy")
        )
        batch_op.add_column(sa.Column("calibration_note", sa.JSON(), nullable=True))  # type: ignore[attr-defined]

    _rebuild_session_runs(sqlite, SESSION_RUN_COLUMNS_0003, change, _session_runs_table(False))
    if sqlite:
        for _name, sql in _session_run_triggers(SESSION_RUN_COLUMNS):
            op.execute(sql)
        for event in ("INSERT", "UPDATE", "DELETE"):
            op.execute(_trigger("calibrations", event)[1])


def downgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    if sqlite:
        for event in ("INSERT", "UPDATE", "DELETE"):
            op.execute(f"DROP TRIGGER IF EXISTS {_trigger('calibrations', event)[0]}")
    op.drop_index("ix_calibrations_patient_id", table_name="calibrations")
    op.drop_table("calibrations")
    # calibration runs played no plan: they cannot stay in a table whose runs all have one
    op.execute(
        "DELETE FROM telemetry_chunks WHERE run_id IN (SELECT id FROM session_runs WHERE kind = 'calibration')"
    )
    for table in ("block_metrics", "session_notes", "goal_ratings"):
        op.execute(
            f"DELETE FROM {table} WHERE run_id IN (SELECT id FROM session_runs WHERE kind = 'calibration')"
        )
    op.execute(
        "UPDATE safety_events SET run_id = NULL "
        "WHERE run_id IN (SELECT id FROM session_runs WHERE kind = 'calibration')"
    )
    op.execute("DELETE FROM session_runs WHERE kind = 'calibration'")

    def change(batch_op: object) -> None:
        batch_op.drop_column("calibration_note")  # type: ignore[attr-defined]
        batch_op.drop_column("kind")  # type: ignore[attr-defined]
        batch_op.alter_column("plan_version_id", existing_type=sa.Integer(), nullable=False)  # type: ignore[attr-defined]

    _rebuild_session_runs(sqlite, SESSION_RUN_COLUMNS, change, _session_runs_table(True))
    if sqlite:
        for _name, sql in _session_run_triggers(SESSION_RUN_COLUMNS_0003):
            op.execute(sql)
