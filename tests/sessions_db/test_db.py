"""sessions_db.db: pragmas, migrations up and down, the migrated schema matches the models."""

from __future__ import annotations

import dbkit  # noqa: E402
import pytest
from sqlalchemy import inspect, text

from sessions_db.db import Database, current_revision, downgrade, head_revision, normalise_url, upgrade
from sessions_db.models import Base

# the db / sqlite_db fixtures (see dbkit for why they are not in a conftest.py)
db, sqlite_db = dbkit.db, dbkit.sqlite_db


def test_Data_sqlite_pragmas_wal_full_foreign_keys_busy_timeout(sqlite_db: Database) -> None:
    with sqlite_db.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000


def test_Data_foreign_keys_enforced(db: Database) -> None:
    from sqlalchemy.exc import IntegrityError

    from sessions_db.models import Patient

    with pytest.raises(IntegrityError), db.transaction() as s:
        s.add(
            Patient(
                clinician_id=999,
                code="X",
                display_name="x",
                affected_side="left",
                notes="",
                theta_min_deg=0,
                theta_max_deg=30,
                speed_limit_deg_s=30,
                p_max_bar=4,
            )
        )


def test_migrations_up_to_head_and_down_to_base(db: Database) -> None:
    assert current_revision(db.engine) == head_revision()
    tables = set(inspect(db.engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    downgrade(db.engine, "base")
    assert current_revision(db.engine) is None
    assert not set(Base.metadata.tables) & set(inspect(db.engine).get_table_names())
    upgrade(db.engine)
    assert current_revision(db.engine) == head_revision()


def test_upgrade_at_start_up_is_idempotent(db: Database) -> None:
    db.upgrade()
    db.upgrade()
    assert current_revision(db.engine) == head_revision()


def test_migrated_schema_matches_models(db: Database) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    with db.engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diffs == []


def test_normalise_url_uses_psycopg3() -> None:
    assert normalise_url("postgresql://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalise_url("sqlite:///x.db") == "sqlite:///x.db"


def test_Data_write_transactions_begin_immediate(sqlite_db: Database) -> None:
    # A write session holds the write lock from its first statement: a second writer waits (busy_timeout)
    # instead of failing on a read-to-write upgrade.
    with sqlite_db.write_session() as s, s.begin():
        s.execute(text("SELECT 1"))
        raw = s.connection().connection.dbapi_connection
        assert raw.in_transaction
