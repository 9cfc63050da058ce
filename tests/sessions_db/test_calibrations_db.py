"""Calibrations in the database: versions per patient, audited, never overwritten; the calibration run
(no plan) beside therapy runs; migration 0004_calib keeps the runs and telemetry already stored."""

from __future__ import annotations

import dbkit  # noqa: E402
import numpy as np
import pytest
from sqlalchemy import inspect, select

from sessions_db import calibrations as cals
from sessions_db import runs
from sessions_db.db import Database, downgrade, upgrade
from sessions_db.errors import Conflict, NotFound
from sessions_db.models import AuditLog, Calibration, Clinician, Patient, SessionRun, TelemetryChunkRow

db = dbkit.db
sqlite_db = dbkit.sqlite_db
NOW = dbkit.NOW
ESTIMATES = {"inertia_kgm2": 0.02, "fit_r2": 0.97}


def _completed_calibration_run(db: Database, cid: int, pid: int, station: str = "st-1") -> int:
    with db.transaction() as s:
        run = cals.start_calibration_run(s, s.get(Clinician, cid), s.get(Patient, pid), station, now=NOW)
        runs.finish_run(s, run, status="completed", ended_at=NOW)
        return run.id


def test_calibrations_are_versioned_per_patient_audited_and_never_overwritten(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    _, other, _ = dbkit.setup_patient(db, code="P2")
    r1 = _completed_calibration_run(db, cid, pid)
    r2 = _completed_calibration_run(db, cid, pid)
    r3 = _completed_calibration_run(db, cid, other)
    with db.transaction() as s:
        c1 = cals.store_calibration(s, s.get(SessionRun, r1), ESTIMATES, usable=True, now=NOW)
        c2 = cals.store_calibration(
            s, s.get(SessionRun, r2), {**ESTIMATES, "fit_r2": 0.3}, usable=False, reason="poor fit", now=NOW
        )
        c3 = cals.store_calibration(s, s.get(SessionRun, r3), ESTIMATES, usable=True, now=NOW)
        ids = (c1.id, c2.id, c3.id)
        assert (c1.version, c2.version, c3.version) == (1, 2, 1)  # per patient
        assert s.get(SessionRun, r2).calibration_note == {
            "stored": True,
            "calibration_id": c2.id,
            "version": 2,
        }
    with db.transaction() as s, pytest.raises(Conflict, match="already been stored"):
        cals.store_calibration(s, s.get(SessionRun, r1), {"inertia_kgm2": 9.0}, usable=True)
    with db.read_session() as s:
        alice = s.get(Clinician, cid)
        listed = cals.list_calibrations(s, alice, pid)
        assert [c.version for c in listed] == [2, 1]  # newest first
        assert listed[1].estimates == ESTIMATES  # version 1 as it was stored
        assert cals.latest(s, pid).version == 2
        assert cals.latest(s, pid, usable_only=True).version == 1
        audits = s.scalars(
            select(AuditLog).where(AuditLog.action == "calibration.create").order_by(AuditLog.id)
        ).all()
        assert [a.entity_id for a in audits] == list(ids)
        assert audits[1].new["reason"] == "poor fit" and audits[1].new["usable"] is False


def test_a_calibration_needs_a_completed_calibration_run(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    with db.transaction() as s:
        run = cals.start_calibration_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", now=NOW)
        with pytest.raises(Conflict, match="running, not completed"):
            cals.store_calibration(s, run, ESTIMATES, usable=True)
        runs.finish_run(s, run, status="stopped", ended_at=NOW)
        cals.no_calibration(s, run, "the calibration was stopped before it ended")
        run_id = run.id
    with db.read_session() as s:
        assert s.get(SessionRun, run_id).calibration_note == {
            "stored": False,
            "reason": "the calibration was stopped before it ended",
        }
        assert s.scalars(select(Calibration)).all() == []
        assert cals.runs_to_estimate(s, "st-1") == []  # said why: nothing left to do


def test_one_running_run_per_station_counts_calibrations(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    with db.transaction() as s:
        cals.start_calibration_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", now=NOW)
    with db.transaction() as s, pytest.raises(Conflict, match="is running session run"):
        cals.start_calibration_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", now=NOW)


def test_another_clinicians_patient_has_no_calibrations_to_see(db: Database) -> None:
    cid, pid, _ = dbkit.setup_patient(db)
    bob, _, _ = dbkit.setup_patient(db, username="bob", code="P9")
    with db.read_session() as s, pytest.raises(NotFound):
        cals.list_calibrations(s, s.get(Clinician, bob), pid)


def test_migration_0004_keeps_stored_runs_and_telemetry(tmp_path) -> None:
    d = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        d.upgrade()
        cid, pid, plan_id = dbkit.setup_patient(d)
        with d.transaction() as s:
            from sessions_db.models import PlanVersion

            v = s.scalars(select(PlanVersion).where(PlanVersion.plan_id == plan_id)).one()
            run = SessionRun(
                patient_id=pid, plan_version_id=v.id, station="st-1", status="completed", samples=0
            )
            s.add(run)
            s.flush()
            runs.add_telemetry(s, run.id, 0, 0.0, {"t_s": np.arange(5) / 1000.0, "theta_deg": np.ones(5)})
            run_id = run.id
        downgrade(d.engine, "0003_api")  # the schema before calibrations, with the run kept
        upgrade(d.engine)
        with d.read_session() as s:
            run = s.get(SessionRun, run_id)
            assert run.kind == "therapy" and run.samples == 5 and run.plan_version_id is not None
            assert (
                s.scalar(select(TelemetryChunkRow.n_samples).where(TelemetryChunkRow.run_id == run_id)) == 5
            )
        names = {i["name"] for i in inspect(d.engine).get_indexes("session_runs")}
        assert {"ux_session_runs_station_running", "ix_session_runs_patient_id"} <= names
    finally:
        d.dispose()
