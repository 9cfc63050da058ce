"""Fixtures: a migrated database on SQLite (a temp file) and, when REHAB_TEST_POSTGRES_URL is set, on PostgreSQL
(one fresh schema per test)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
from sqlalchemy import create_engine, text

from sessions_db.db import Database

PG_URL = os.environ.get("REHAB_TEST_POSTGRES_URL")
PG_SKIP = "REHAB_TEST_POSTGRES_URL is not set (no PostgreSQL server; .ci/run provides one)"


def _sqlite(tmp_path) -> Iterator[Database]:
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    db.upgrade()
    yield db
    db.dispose()


def _postgres() -> Iterator[Database]:
    if not PG_URL:
        pytest.skip(PG_SKIP)
    from sessions_db.db import normalise_url

    schema = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(normalise_url(PG_URL))
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    db = Database(PG_URL, connect_args={"options": f"-csearch_path={schema}"})
    try:
        db.upgrade()
        yield db
    finally:
        db.dispose()
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db(request, tmp_path) -> Iterator[Database]:
    gen = _sqlite(tmp_path) if request.param == "sqlite" else _postgres()
    yield from gen


@pytest.fixture
def sqlite_db(tmp_path) -> Iterator[Database]:
    yield from _sqlite(tmp_path)
