"""LOG-1 / LOG-3: audit rows are written in the same transaction as the change and cannot be changed."""

from __future__ import annotations

import dbkit  # noqa: E402
import pytest
from sqlalchemy import delete, func, select, text, update
from sqlalchemy.exc import DBAPIError

from sessions_db import audit
from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import AuditLog, Patient
from sessions_db.patients import create_patient, update_patient

# the db / sqlite_db fixtures (see dbkit for why they are not in a conftest.py)
db, sqlite_db = dbkit.db, dbkit.sqlite_db

PATIENT = dict(
    code="P-1",
    display_name="Jane Roe",
    affected_side="left",
    notes="lives at 1 Main St",
    theta_min_deg=0.0,
    theta_max_deg=40.0,
    speed_limit_deg_s=30.0,
    p_max_bar=4.0,
)


def _count(db: Database) -> int:
    with db.read_session() as s:
        return int(s.scalar(select(func.count()).select_from(AuditLog)) or 0)


def test_LOG_1_audit_row_in_same_transaction(db: Database) -> None:
    with db.transaction() as s:
        c = create_clinician(s, username="a", display_name="A", password_hash="h")
    before = _count(db)
    with pytest.raises(RuntimeError), db.transaction() as s:
        create_patient(s, c, PATIENT)
        raise RuntimeError("the change fails after the audit row was added")
    assert _count(db) == before  # rolled back together
    with db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(Patient)) == 0
    with db.transaction() as s:
        p = create_patient(s, c, PATIENT)
    with db.transaction() as s:
        p = s.get(Patient, p.id)
        update_patient(s, c, p, {"theta_max_deg": 45.0})
    with db.read_session() as s:
        rows = list(s.scalars(select(AuditLog).where(AuditLog.entity == "patient").order_by(AuditLog.id)))
    assert [r.action for r in rows] == ["patient.create", "patient.limits_change"]
    assert (
        rows[1].actor_id == c.id
        and rows[1].old == {"theta_max_deg": 40.0}
        and rows[1].new == {"theta_max_deg": 45.0}
    )


def test_LOG_1_audit_rows_cannot_be_updated_or_deleted(db: Database) -> None:
    with db.transaction() as s:
        audit.record(s, actor_id=None, action="x", entity="test", entity_id=1, new={"a": 1})
    for stmt in (update(AuditLog).values(action="forged"), delete(AuditLog)):
        with pytest.raises(DBAPIError, match="append-only"), db.transaction() as s:
            s.execute(stmt)
    if db.dialect == "postgresql":
        with pytest.raises(DBAPIError, match="append-only"), db.transaction() as s:
            s.execute(text("TRUNCATE audit_log CASCADE"))
    with db.read_session() as s:
        assert [r.action for r in s.scalars(select(AuditLog))] == ["x"]


def test_LOG_3_audit_redacts_patient_identifiers(db: Database) -> None:
    with db.transaction() as s:
        c = create_clinician(s, username="a", display_name="A", password_hash="secret-hash")
        p = create_patient(s, c, PATIENT)
        update_patient(s, c, p, {"display_name": "Jane Q. Roe", "notes": "phone 555"})
    with db.read_session() as s:
        text_all = " ".join(repr((r.old, r.new)) for r in s.scalars(select(AuditLog)))
    for secret in ("Jane", "Main St", "555", "secret-hash"):
        assert secret not in text_all
    assert "<redacted>" in text_all and "P-1" in text_all
