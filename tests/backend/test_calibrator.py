"""The calibrator picks up at start-up what a restart left undone: a calibration run that ended but was
not estimated is estimated and stored, one the restart interrupted gives no calibration and says why."""

from __future__ import annotations

import datetime as dt

import numpy as np

from backend.calibrator import Calibrator
from backend.engine.offline import run_plan_offline
from backend.engine.types import PatientLimits
from control_core.calibration import station_calibration
from sessions_db import calibrations as cals
from sessions_db import runs
from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import Calibration, Clinician, Patient, SessionRun
from sessions_db.outcomes import recover_interrupted
from sessions_db.patients import create_patient

NOW = dt.datetime(2026, 3, 2, 8, 0, tzinfo=dt.UTC)
PATIENT = {
    "code": "P1",
    "display_name": "Ann",
    "affected_side": "left",
    "notes": "",
    "theta_min_deg": 0.0,
    "theta_max_deg": 40.0,
    "speed_limit_deg_s": 60.0,
    "p_max_bar": 4.0,
}


def _setup(tmp_path) -> tuple[Database, int, int]:
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    db.upgrade()
    with db.transaction() as s:
        c = create_clinician(s, username="alice", display_name="A", password_hash="x")
        p = create_patient(s, c, PATIENT)
        return db, c.id, p.id


def _start(db: Database, cid: int, pid: int) -> int:
    with db.transaction() as s:
        return cals.start_calibration_run(s, s.get(Clinician, cid), s.get(Patient, pid), "st-1", now=NOW).id


def test_a_calibration_run_left_unestimated_by_a_restart_is_estimated_at_start_up(tmp_path) -> None:
    db, cid, pid = _setup(tmp_path)
    run_id = _start(db, cid, pid)
    seq, ctl = station_calibration(0.0, 40.0, 60.0)
    r = run_plan_offline(str(run_id), seq, PatientLimits(0.0, 40.0, 60.0, 4.0), None, ctl)
    assert r.outcome.status == "completed"
    with db.transaction() as s:
        for i, chunk in enumerate(r.chunks):
            runs.add_telemetry(
                s, run_id, i, chunk.t0_s, {k: np.asarray(v) for k, v in chunk.channels.items()}
            )
        runs.finish_run(s, s.get(SessionRun, run_id), status="completed", ended_at=NOW)
    calibrator = Calibrator(db, "st-1", lambda: NOW)
    calibrator.start()
    try:
        assert calibrator.flush(60.0)
    finally:
        calibrator.stop()
    with db.read_session() as s:
        (cal,) = s.query(Calibration).all()
        assert (cal.version, cal.run_id, cal.usable, cal.created_by) == (1, run_id, True, cid)
        assert s.get(SessionRun, run_id).calibration_note["stored"] is True
    db.dispose()


def test_a_calibration_interrupted_by_a_restart_gives_none_and_says_why(tmp_path) -> None:
    db, cid, pid = _setup(tmp_path)
    run_id = _start(db, cid, pid)
    with db.transaction() as s:
        assert recover_interrupted(s, "st-1") == [run_id]  # the server restarted during the calibration
    calibrator = Calibrator(db, "st-1", lambda: NOW)
    calibrator.start()
    try:
        assert calibrator.flush(30.0)
    finally:
        calibrator.stop()
    with db.read_session() as s:
        assert s.query(Calibration).count() == 0
        assert s.get(SessionRun, run_id).calibration_note == {
            "stored": False,
            "reason": "the server stopped during the calibration: no calibration was stored",
        }
    db.dispose()
