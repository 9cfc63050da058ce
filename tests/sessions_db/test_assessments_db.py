"""Assessments in the database: versions per patient, audited, never overwritten; the assessment run
(no plan) keeps its plan in its note until it is answered; migration 0005_assess keeps stored runs."""

from __future__ import annotations

import dbkit  # noqa: E402
import pytest
from sqlalchemy import inspect, select

from sessions_db import assessments as asm
from sessions_db import runs
from sessions_db.db import Database, downgrade, upgrade
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.models import AssessmentRow, AuditLog, Clinician, Patient, SessionRun

db = dbkit.db
NOW = dbkit.NOW
PLAN = {
    "assessment": "prom",
    "limits": {"theta_min_deg": 0.0, "theta_max_deg": 40.0, "speed_cap_deg_s": 60.0},
    "settings": {"stop_torque_nm": 1.0},
}
FINDINGS = [{"quantity": "prom_range_deg", "value": 30.0, "unit": "deg", "uncertainty": 1.0}]


def _completed_run(db: Database, cid: int, pid: int, kind: str = "prom") -> int:
    with db.transaction() as s:
        run = asm.start_assessment_run(
            s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", {**PLAN, "assessment": kind}, now=NOW
        )
        runs.finish_run(s, run, status="completed", ended_at=NOW)
        return run.id


def test_assessments_are_versioned_per_patient_audited_and_never_overwritten(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    _, other, _ = dbkit.setup_patient(db, code="P2")
    r1 = _completed_run(db, cid, pid)
    r2 = _completed_run(db, cid, pid, "stretch")
    r3 = _completed_run(db, cid, other)
    with db.read_session() as s:
        assert asm.runs_to_analyse(s, "st-1") == [r1, r2, r3]  # ended, not answered
    with db.transaction() as s:
        a1 = asm.store_assessment(s, s.get(SessionRun, r1), FINDINGS, usable=True, notes=["n"], now=NOW)
        a2 = asm.store_assessment(s, s.get(SessionRun, r2), [], usable=False, reason="too slow", now=NOW)
        a3 = asm.store_assessment(s, s.get(SessionRun, r3), FINDINGS, usable=True, now=NOW)
        ids = (a1.id, a2.id, a3.id)
        assert (a1.version, a2.version, a3.version) == (1, 2, 1)  # per patient, every kind together
        assert (a1.kind, a2.kind) == ("prom", "stretch")
        assert a1.settings == {"limits": PLAN["limits"], "settings": PLAN["settings"]}
        note = s.get(SessionRun, r2).calibration_note
        assert note["stored"] is True and note["assessment_id"] == a2.id and note["version"] == 2
        assert note["assessment"] == "stretch"  # the plan stays beside the answer
    with db.transaction() as s, pytest.raises(Conflict, match="already been stored"):
        asm.store_assessment(s, s.get(SessionRun, r1), [], usable=True)
    with db.read_session() as s:
        alice = s.get(Clinician, cid)
        assert asm.runs_to_analyse(s, "st-1") == []
        assert [a.version for a in asm.list_assessments(s, alice, pid)] == [2, 1]  # newest first
        assert [a.version for a in asm.list_assessments(s, alice, pid, "prom")] == [1]
        assert asm.get_latest(s, alice, pid).version == 2
        assert asm.get_latest(s, alice, pid, "prom").findings == FINDINGS  # version 1 as stored
        assert [a.version for a in asm.trend(s, pid)] == [1]  # the unusable one is not in the trend
        with pytest.raises(NotFound, match="no stretch assessment yet"):
            asm.get_latest(s, alice, other, "stretch")
        with pytest.raises(Invalid, match="'grip' is not an assessment"):
            asm.list_assessments(s, alice, pid, "grip")
        audits = s.scalars(
            select(AuditLog).where(AuditLog.action == "assessment.create").order_by(AuditLog.id)
        ).all()
        assert [a.entity_id for a in audits] == list(ids)
        assert audits[1].new["reason"] == "too slow" and audits[1].new["kind"] == "stretch"


def test_an_assessment_needs_a_completed_assessment_run_and_a_stopped_one_says_why(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    with db.transaction() as s:
        run = asm.start_assessment_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", PLAN, now=NOW)
        with pytest.raises(Conflict, match="running, not completed"):
            asm.store_assessment(s, run, FINDINGS, usable=True)
        runs.finish_run(s, run, status="stopped", ended_at=NOW)
        asm.no_assessment(s, run, "the assessment was stopped before it ended")
        run_id = run.id
    with db.read_session() as s:
        note = s.get(SessionRun, run_id).calibration_note
        assert note["stored"] is False and note["reason"] == "the assessment was stopped before it ended"
        assert s.scalars(select(AssessmentRow)).all() == []
        assert asm.runs_to_analyse(s, "st-1") == []
        assert s.scalars(select(AuditLog).where(AuditLog.action == "assessment.not_stored")).one()


def test_an_assessment_run_counts_as_the_stations_running_run_and_its_kind_is_checked(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    with db.transaction() as s:
        asm.start_assessment_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", PLAN, now=NOW)
    with db.transaction() as s, pytest.raises(Conflict, match="is running session run"):
        asm.start_assessment_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", PLAN, now=NOW)
    with db.transaction() as s, pytest.raises(Invalid, match="not an assessment"):
        asm.start_assessment_run(
            s, s.get(Clinician, cid), s.get(Patient, pid), "st-2", {**PLAN, "assessment": "grip"}
        )


def test_another_clinicians_patient_has_no_assessments_to_see(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    bob, _, _ = dbkit.setup_patient(db, username="bob", code="P9")
    with db.read_session() as s, pytest.raises(NotFound):
        asm.list_assessments(s, s.get(Clinician, bob), pid)


def test_migration_0005_down_and_up_keeps_the_assessment_runs(tmp_path) -> None:
    d = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        d.upgrade()
        cid, pid, _ = dbkit.setup_patient(d)
        run_id = _completed_run(d, cid, pid)
        downgrade(d.engine, "0004_calib")
        assert "assessments" not in inspect(d.engine).get_table_names()
        upgrade(d.engine)
        with d.read_session() as s:
            run = s.get(SessionRun, run_id)
            assert run.kind == "assessment" and run.calibration_note["assessment"] == "prom"
            assert asm.runs_to_analyse(s, "st-1") == [run_id]
    finally:
        d.dispose()
