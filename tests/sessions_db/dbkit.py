"""Fixtures and helpers for the data-layer tests (imported as ``dbkit``: the test directories are not packages;
the fixtures live here, not in a conftest.py, because ``--doctest-modules`` imports every conftest as
``conftest`` and two of them would clash).

``db``: a migrated database on SQLite (a temp file) and, when REHAB_TEST_POSTGRES_URL is set, on PostgreSQL
(one fresh schema per test). ``sqlite_db``: SQLite only.
"""

from __future__ import annotations

import datetime as dt
import os
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import create_engine, text

from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import Clinician, Patient, Plan
from sessions_db.patients import create_patient
from sessions_db.plans import create_plan

NOW = dt.datetime(2026, 3, 2, 8, 0, tzinfo=dt.UTC)
CONVEX = {
    "kind": "convex",
    "low_deg": 0.2,
    "high_deg": 16.0,
    "period_s": 9.0,
    "cycles": 2,
    "hold_fraction": 0.25,
}
RULE = {
    "after_sessions": 2,
    "max_steady_state_error_deg": 1.0,
    "max_assistance_share": 0.8,
    "extend_deg": 3.0,
}


def patient_values(code: str = "P1", **kw: Any) -> dict[str, Any]:
    return {
        "code": code,
        "display_name": "Ann",
        "affected_side": "left",
        "notes": "",
        "theta_min_deg": 0.0,
        "theta_max_deg": 40.0,
        "speed_limit_deg_s": 60.0,
        "p_max_bar": 4.0,
        **kw,
    }


def setup_patient(
    db: Database,
    username: str = "alice",
    code: str = "P1",
    blocks: list[dict[str, Any]] | None = None,
    **kw: Any,
) -> tuple[int, int, int]:
    """(clinician id, patient id, plan id)."""
    with db.transaction() as s:
        c = s.query(Clinician).filter_by(username=username).one_or_none()
        if c is None:
            c = create_clinician(s, username=username, display_name=username, password_hash="x")
        p = create_patient(s, c, patient_values(code, **kw))
        plan = create_plan(s, c, p, name="plan", blocks=blocks or [CONVEX], progression=RULE)
        return c.id, p.id, plan.id


def load(s: Any, cid: int, pid: int, plan_id: int) -> tuple[Clinician, Patient, Plan]:
    return s.get(Clinician, cid), s.get(Patient, pid), s.get(Plan, plan_id)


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
