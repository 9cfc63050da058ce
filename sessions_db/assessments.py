"""Robot assessments of a patient: the assessment run and its stored versions.

An assessment run is a :class:`SessionRun` of kind ``"assessment"`` (no plan version, no booking); its
``calibration_note`` holds the assessment's plan (kind, the patient's limits, the settings) from the
start, so that its record can be analysed later, even after a restart. When it completes, its telemetry
is analysed off the control loop (``backend.calibrator``) and stored here as the patient's next version;
a run that did not complete stores none, and its note says why. Versions are never updated or deleted;
every step is audited.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Invalid, NotFound
from sessions_db.models import AssessmentRow, Clinician, Patient, SessionRun, utcnow
from sessions_db.patients import get_patient
from sessions_db.runs import RESULT_REASON_MAX, check_storable, record_not_stored, start_unplanned_run

KINDS = ("prom", "stretch")


def start_assessment_run(
    session: Session,
    actor: Clinician,
    patient: Patient,
    station: str,
    plan_note: dict[str, Any],
    *,
    now: dt.datetime | None = None,
) -> SessionRun:
    """Record that an assessment of ``patient`` starts now on ``station`` (status ``running``);
    ``plan_note``: the plan (``{"assessment": kind, "limits", "settings"}``)."""
    kind = plan_note.get("assessment")
    if kind not in KINDS:
        raise Invalid("kind", f"{kind!r} is not an assessment; allowed: {', '.join(KINDS)}")
    return start_unplanned_run(
        session, actor, patient, station, "assessment", note=plan_note, audited={"assessment": kind}, now=now
    )


def next_version(session: Session, patient_id: int) -> int:
    last = session.scalar(
        select(func.max(AssessmentRow.version)).where(AssessmentRow.patient_id == patient_id)
    )
    return int(last or 0) + 1


def store_assessment(
    session: Session,
    run: SessionRun,
    findings: list[dict[str, Any]],
    *,
    usable: bool,
    reason: str = "",
    notes: list[str] | None = None,
    now: dt.datetime | None = None,
) -> AssessmentRow:
    """The patient's next assessment version from ``run`` (a completed assessment run)."""
    check_storable(session, run, "assessment", AssessmentRow)
    plan = dict(run.calibration_note or {})
    row = AssessmentRow(
        patient_id=run.patient_id,
        version=next_version(session, run.patient_id),
        kind=str(plan.get("assessment")),
        station=run.station,
        run_id=run.id,
        created_by=run.started_by,
        created_at=now or utcnow(),
        settings={"limits": plan.get("limits"), "settings": plan.get("settings")},
        findings=list(findings),
        notes=[str(n) for n in (notes or [])],
        usable=bool(usable),
        reason=reason[:RESULT_REASON_MAX],
    )
    session.add(row)
    session.flush()
    run.calibration_note = {**plan, "stored": True, "assessment_id": row.id, "version": row.version}
    audit.record(
        session,
        actor_id=run.started_by,
        action="assessment.create",
        entity="assessment",
        entity_id=row.id,
        new={
            "patient_id": row.patient_id,
            "version": row.version,
            "kind": row.kind,
            "run_id": run.id,
            "usable": row.usable,
            "reason": row.reason,
        },
        at=row.created_at,
    )
    return row


def no_assessment(session: Session, run: SessionRun, reason: str, *, now: dt.datetime | None = None) -> None:
    """Record on ``run`` (an assessment run) that it gave no assessment, and why."""
    record_not_stored(session, run, "assessment", reason, now=now)


def _check_kind(kind: str | None) -> None:
    if kind is not None and kind not in KINDS:
        raise Invalid("kind", f"{kind!r} is not an assessment; allowed: {', '.join(KINDS)}")


def list_assessments(
    session: Session, actor: Clinician, patient_id: int, kind: str | None = None
) -> list[AssessmentRow]:
    """The patient's assessments (of ``kind``, or all), newest first."""
    _check_kind(kind)
    get_patient(session, actor, patient_id)
    q = select(AssessmentRow).where(AssessmentRow.patient_id == patient_id)
    if kind is not None:
        q = q.where(AssessmentRow.kind == kind)
    return list(session.scalars(q.order_by(AssessmentRow.version.desc())))


def get_latest(session: Session, actor: Clinician, patient_id: int, kind: str | None = None) -> AssessmentRow:
    rows = list_assessments(session, actor, patient_id, kind)
    if not rows:
        what = f"no {kind} assessment" if kind else "no assessment"
        raise NotFound("patient_id", f"patient {patient_id} has {what} yet")
    return rows[0]


def last_assessment_runs(session: Session, patient_id: int) -> dict[str, SessionRun]:
    """The patient's last assessment run of each kind."""
    out: dict[str, SessionRun] = {}
    runs = session.scalars(
        select(SessionRun)
        .where(SessionRun.patient_id == patient_id, SessionRun.kind == "assessment")
        .order_by(SessionRun.id.desc())
        .limit(50)
    )
    for run in runs:
        kind = (run.calibration_note or {}).get("assessment")
        if isinstance(kind, str) and kind not in out:
            out[kind] = run
    return out


def runs_to_analyse(session: Session, station: str) -> list[int]:
    """Assessment runs of ``station`` that ended and have no answer yet (a restart may have come between
    the run's end and its analysis)."""
    rows = session.execute(
        select(SessionRun.id, SessionRun.calibration_note)
        .where(
            SessionRun.station == station,
            SessionRun.kind == "assessment",
            SessionRun.status != "running",
        )
        .order_by(SessionRun.id)
    ).all()
    return [rid for rid, note in rows if not isinstance(note, dict) or "stored" not in note]


def trend(session: Session, patient_id: int) -> list[AssessmentRow]:
    """The patient's usable assessments, oldest first (the progress report's trend)."""
    return list(
        session.scalars(
            select(AssessmentRow)
            .where(AssessmentRow.patient_id == patient_id, AssessmentRow.usable.is_(True))
            .order_by(AssessmentRow.version)
        )
    )
