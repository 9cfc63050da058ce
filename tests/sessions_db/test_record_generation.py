"""record_generation (migration 0002): SQLite triggers count every change to a clinical record, and none
of telemetry, logins or a run's running sample count. The hot-read cache keeps a read while the count
stays put (backend/api/read_cache.py), so a table or column the triggers miss would be a stale read."""

from __future__ import annotations

import re
import sqlite3

import dbkit  # noqa: E402
import numpy as np
from sqlalchemy import select

from sessions_db import runs
from sessions_db.db import Database
from sessions_db.models import Base, PlanVersion, SessionRun

sqlite_db = dbkit.sqlite_db

# Tables no cached read shows, or that only ever change beside a counted one.
NOT_COUNTED = {"telemetry_chunks", "auth_sessions", "audit_log", "record_generation", "login_throttle"}
TELEMETRY_COLUMNS = {"samples"}  # session_runs: what the telemetry writer updates every second


def _triggers(db: Database) -> dict[str, list[str]]:
    with db.engine.connect() as c:
        rows = c.exec_driver_sql("SELECT tbl_name, sql FROM sqlite_master WHERE type = 'trigger'").all()
    out: dict[str, list[str]] = {}
    for table, sql in rows:
        if "record_generation SET n = n + 1" in sql:
            out.setdefault(table, []).append(sql)
    return out


def test_every_table_of_the_models_is_counted_but_the_exempt_ones(sqlite_db: Database) -> None:
    triggers = _triggers(sqlite_db)
    assert set(triggers) == set(Base.metadata.tables) - NOT_COUNTED
    for table, sqls in triggers.items():
        events = sorted(re.search(r"AFTER (INSERT|UPDATE|DELETE)", sql).group(1) for sql in sqls)  # type: ignore[union-attr]
        assert events == ["DELETE", "INSERT", "UPDATE"], table


def test_every_session_run_column_but_the_sample_count_is_counted(sqlite_db: Database) -> None:
    (update,) = [s for s in _triggers(sqlite_db)["session_runs"] if "AFTER UPDATE" in s]
    columns = re.search(r"UPDATE OF (.*?) ON session_runs", update).group(1)  # type: ignore[union-attr]
    counted = {c.strip() for c in columns.split(",")}
    assert counted == set(SessionRun.__table__.columns.keys()) - TELEMETRY_COLUMNS


def _records(db: Database) -> int:
    v = db.data_version()
    assert v is not None
    return v.records


def test_a_change_by_any_connection_moves_the_count_and_telemetry_does_not(sqlite_db: Database) -> None:
    db = sqlite_db
    _cid, pid, plan_id = dbkit.setup_patient(db)
    with db.transaction() as s:
        version = s.scalars(select(PlanVersion).where(PlanVersion.plan_id == plan_id)).one()
        run = SessionRun(
            patient_id=pid, plan_version_id=version.id, station="st-1", status="running", samples=0
        )
        s.add(run)
        s.flush()
        run_id = run.id
    n = _records(db)
    with db.transaction() as s:  # what the telemetry writer commits every second
        runs.add_telemetry(s, run_id, 0, 0.0, {"t": np.arange(100) * 1e-3})
    after_telemetry = db.data_version()
    assert after_telemetry is not None and after_telemetry.records == n
    other = sqlite3.connect(db.engine.url.database)  # another process: an admin tool, a restore
    with other:
        other.execute("UPDATE patients SET notes = 'x' WHERE id = ?", (pid,))
    assert _records(db) == n + 1
    with other:
        other.execute("UPDATE session_runs SET status = 'completed', samples = 0 WHERE id = ?", (run_id,))
    assert _records(db) == n + 2
    other.close()
