"""Calibrations of the arm for a patient: the calibration run, its stored versions, and the check of later
sessions against the calibration their controller came from.

A calibration run is a :class:`SessionRun` of kind ``"calibration"`` (no plan, no booking). When it
completes, its telemetry is estimated off the control loop (``backend.api.calibrations``) and stored here
as the patient's next version; a run that did not complete stores none, and its ``calibration_note`` says
why. Versions are never updated or deleted; every step is audited.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import NotFound
from sessions_db.models import Calibration, Clinician, Patient, SessionRun, utcnow
from sessions_db.patients import get_patient
from sessions_db.runs import RESULT_REASON_MAX, check_storable, record_not_stored, start_unplanned_run


def start_calibration_run(
    session: Session, actor: Clinician, patient: Patient, station: str, *, now: dt.datetime | None = None
) -> SessionRun:
    """Record that a calibration of ``patient`` starts now on ``station`` (status ``running``)."""
    return start_unplanned_run(session, actor, patient, station, "calibration", now=now)


def next_version(session: Session, patient_id: int) -> int:
    last = session.scalar(select(func.max(Calibration.version)).where(Calibration.patient_id == patient_id))
    return int(last or 0) + 1


def store_calibration(
    session: Session,
    run: SessionRun,
    estimates: dict[str, Any],
    *,
    usable: bool,
    reason: str = "",
    now: dt.datetime | None = None,
) -> Calibration:
    """The patient's next calibration version from ``run`` (a completed calibration run)."""
    check_storable(session, run, "calibration", Calibration)
    cal = Calibration(
        patient_id=run.patient_id,
        version=next_version(session, run.patient_id),
        station=run.station,
        run_id=run.id,
        created_by=run.started_by,
        created_at=now or utcnow(),
        estimates=estimates,
        usable=bool(usable),
        reason=reason[:RESULT_REASON_MAX],
    )
    session.add(cal)
    session.flush()
    run.calibration_note = {"stored": True, "calibration_id": cal.id, "version": cal.version}
    audit.record(
        session,
        actor_id=run.started_by,
        action="calibration.create",
        entity="calibration",
        entity_id=cal.id,
        new={
            "patient_id": cal.patient_id,
            "version": cal.version,
            "run_id": run.id,
            "usable": cal.usable,
            "reason": cal.reason,
        },
        at=cal.created_at,
    )
    return cal


def no_calibration(session: Session, run: SessionRun, reason: str, *, now: dt.datetime | None = None) -> None:
    """Record on ``run`` (a calibration run) that it gave no calibration, and why."""
    record_not_stored(session, run, "calibration", reason, now=now)


def list_calibrations(session: Session, actor: Clinician, patient_id: int) -> list[Calibration]:
    """The patient's calibrations, newest first."""
    get_patient(session, actor, patient_id)
    return list(
        session.scalars(
            select(Calibration)
            .where(Calibration.patient_id == patient_id)
            .order_by(Calibration.version.desc())
        )
    )


def latest(session: Session, patient_id: int, *, usable_only: bool = False) -> Calibration | None:
    q = select(Calibration).where(Calibration.patient_id == patient_id)
    if usable_only:
        q = q.where(Calibration.usable.is_(True))
    return session.scalars(q.order_by(Calibration.version.desc()).limit(1)).first()


def get_latest(session: Session, actor: Clinician, patient_id: int) -> Calibration:
    get_patient(session, actor, patient_id)
    cal = latest(session, patient_id)
    if cal is None:
        raise NotFound("patient_id", f"patient {patient_id} has no calibration yet")
    return cal


def last_calibration_run(session: Session, patient_id: int) -> SessionRun | None:
    return session.scalars(
        select(SessionRun)
        .where(SessionRun.patient_id == patient_id, SessionRun.kind == "calibration")
        .order_by(SessionRun.id.desc())
        .limit(1)
    ).first()


def runs_to_estimate(session: Session, station: str) -> list[int]:
    """Calibration runs of ``station`` that ended and have no calibration note yet (a restart may have
    come between the run's end and its estimate)."""
    return list(
        session.scalars(
            select(SessionRun.id)
            .where(
                SessionRun.station == station,
                SessionRun.kind == "calibration",
                SessionRun.status != "running",
                SessionRun.calibration_note.is_(None),
            )
            .order_by(SessionRun.id)
        )
    )


def used_calibration(run: SessionRun, cal: Calibration) -> None:
    """Note on a therapy session's run that its controller came from ``cal`` (the check comes later)."""
    run.calibration_note = {"calibration_id": cal.id, "version": cal.version, "check": None, "warning": None}


def runs_to_check(session: Session, station: str) -> list[int]:
    """Completed therapy sessions of ``station`` run with a calibration's controller and not checked yet."""
    rows = session.execute(
        select(SessionRun.id, SessionRun.calibration_note).where(
            SessionRun.station == station,
            SessionRun.kind == "therapy",
            SessionRun.status == "completed",
            SessionRun.calibration_note.is_not(None),
        )
    ).all()
    return sorted(
        rid
        for rid, note in rows
        if isinstance(note, dict) and "calibration_id" in note and note.get("check") is None
    )


def record_check(
    session: Session,
    run: SessionRun,
    check: dict[str, Any],
    warning: str | None,
    *,
    now: dt.datetime | None = None,
) -> None:
    """Store how the session ``run`` compared with its calibration; a warning is audited."""
    note = dict(run.calibration_note or {})
    note["check"] = check
    note["warning"] = warning
    run.calibration_note = note
    if warning:
        audit.record(
            session,
            actor_id=None,
            action="calibration.mismatch",
            entity="session_run",
            entity_id=run.id,
            new={"calibration_id": note.get("calibration_id"), "version": note.get("version")},
            at=now or utcnow(),
        )


def current_warning(session: Session, patient_id: int) -> tuple[SessionRun, str] | None:
    """The newest checked session's mismatch warning, while the calibration it names is still the one the
    sessions use (a new calibration clears it)."""
    cal = latest(session, patient_id, usable_only=True)
    if cal is None:
        return None
    runs = session.scalars(
        select(SessionRun)
        .where(
            SessionRun.patient_id == patient_id,
            SessionRun.kind == "therapy",
            SessionRun.calibration_note.is_not(None),
        )
        .order_by(SessionRun.id.desc())
        .limit(20)
    )
    for run in runs:
        note = run.calibration_note or {}
        if note.get("check") is None:
            continue
        if note.get("calibration_id") != cal.id:
            return None
        warning = note.get("warning")
        return (run, str(warning)) if warning else None
    return None
