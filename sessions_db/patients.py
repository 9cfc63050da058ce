"""Patients and their clinician-set limits, checked against the engineering caps when stored (LIM-4).

Visibility: a clinician reaches only their own patients, an admin all of them; a patient that the actor
may not see is reported exactly like one that does not exist (``NotFound``).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select, bindparam, func, or_, select
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.limits import Limits, check_limits
from sessions_db.models import SIDES, Clinician, Patient, SafetyEvent, ScheduledSession, SessionRun, utcnow

FIELDS = (
    "clinician_id",
    "code",
    "display_name",
    "affected_side",
    "notes",
    "theta_min_deg",
    "theta_max_deg",
    "speed_limit_deg_s",
    "p_max_bar",
)
LIMIT_FIELDS = ("theta_min_deg", "theta_max_deg", "speed_limit_deg_s", "p_max_bar")


def snapshot(p: Patient) -> dict[str, Any]:
    return {k: getattr(p, k) for k in FIELDS}


def limits_of(p: Patient) -> Limits:
    return Limits(p.theta_min_deg, p.theta_max_deg, p.speed_limit_deg_s, p.p_max_bar)


def visible(actor: Clinician) -> Select[Any]:
    q = select(Patient)
    return q if actor.role == "admin" else q.where(Patient.clinician_id == actor.id)


# Hot-path statements built once: building a statement and its cache key costs more than running it.
_BY_ID = select(Patient).where(Patient.id == bindparam("pid"))
_BY_ID_OWN = _BY_ID.where(Patient.clinician_id == bindparam("cid"))


def get_patient(session: Session, actor: Clinician, patient_id: int, *, for_update: bool = False) -> Patient:
    q = _BY_ID if actor.role == "admin" else _BY_ID_OWN
    if for_update and session.get_bind().dialect.name == "postgresql":
        q = q.with_for_update()
    p = session.scalar(q, {"pid": patient_id, "cid": actor.id})
    if p is None:
        raise NotFound("patient_id", f"patient {patient_id} not found")
    return p


def list_patients(session: Session, actor: Clinician, *, offset: int = 0, limit: int = 100) -> list[Patient]:
    return list(session.scalars(visible(actor).order_by(Patient.id).offset(offset).limit(limit)))


def _check(session: Session, values: dict[str, Any], actor: Clinician, patient_id: int | None) -> None:
    if values["affected_side"] not in SIDES:
        raise Invalid("affected_side", f"affected_side={values['affected_side']!r} must be left or right")
    check_limits(Limits(*(float(values[k]) for k in LIMIT_FIELDS)))
    if values["clinician_id"] != actor.id and actor.role != "admin":
        raise Invalid("clinician_id", "only an admin can assign a patient to another clinician")
    owner = session.get(Clinician, values["clinician_id"])
    if owner is None or not owner.active:
        raise Invalid("clinician_id", f"clinician {values['clinician_id']} does not exist or is inactive")
    dup = session.scalar(select(Patient.id).where(Patient.code == values["code"]))
    if dup is not None and dup != patient_id:
        raise Conflict("code", f"patient code {values['code']!r} is already in use")


def create_patient(session: Session, actor: Clinician, values: dict[str, Any]) -> Patient:
    values = {"notes": "", "clinician_id": actor.id, **{k: v for k, v in values.items() if v is not None}}
    missing = [k for k in FIELDS if k not in values]
    if missing:
        raise Invalid(missing[0], f"{missing[0]} is required")
    _check(session, values, actor, None)
    p = Patient(**{k: values[k] for k in FIELDS})
    session.add(p)
    session.flush()
    audit.record(
        session, actor_id=actor.id, action="patient.create", entity="patient", entity_id=p.id, new=snapshot(p)
    )
    return p


def update_patient(session: Session, actor: Clinician, p: Patient, changes: dict[str, Any]) -> Patient:
    old = snapshot(p)
    merged = {**old, **changes}
    _check(session, merged, actor, p.id)
    for k, v in changes.items():
        setattr(p, k, v)
    p.updated_at = utcnow()
    o, n = audit.diff(old, snapshot(p))
    if n:
        action = "patient.limits_change" if set(n) & set(LIMIT_FIELDS) else "patient.update"
        audit.record(
            session, actor_id=actor.id, action=action, entity="patient", entity_id=p.id, old=o, new=n
        )
    return p


#: What a patient's row in the list says of them (``status`` of :func:`overview`):
#: ``attention``: a safety event not yet acknowledged; ``new``: no session run yet; ``active``: a session
#: in the last :data:`ACTIVE_DAYS` days or one booked; ``inactive``: neither.
OVERVIEW_STATUSES = ("attention", "new", "active", "inactive")
ACTIVE_DAYS = 30
MAX_OVERVIEW = 5000  # patients one list is computed over (a clinic's whole roll, several times over)


@dataclass(frozen=True)
class PatientRow:
    """One patient in the list: the patient, their last and next session, and what needs doing."""

    patient: Patient
    last_run_at: dt.datetime | None
    last_run_status: str | None
    next_session_at: dt.datetime | None
    runs_recent: int
    open_alarms: int
    status: str


def overview(
    session: Session,
    actor: Clinician,
    now: dt.datetime,
    *,
    q: str | None = None,
    status: str | None = None,
    side: str | None = None,
    offset: int = 0,
    limit: int = 100,
) -> tuple[int, list[PatientRow]]:
    """The patients ``actor`` may see, with their last and next therapy session (calibration runs are not
    sessions here) and status, filtered (``q``: part of
    the code or name, any case; ``status``: one of :data:`OVERVIEW_STATUSES`; ``side``), the ones needing
    attention first, then by their next session, then by code. Returns (how many match, the page)."""
    if status is not None and status not in OVERVIEW_STATUSES:
        raise Invalid("status", f"status={status!r} must be one of {', '.join(OVERVIEW_STATUSES)}")
    if side is not None and side not in SIDES:
        raise Invalid("side", f"side={side!r} must be left or right")
    pq = visible(actor)
    if q:
        needle = q.lower()
        pq = pq.where(
            or_(
                func.lower(Patient.code).contains(needle, autoescape=True),
                func.lower(Patient.display_name).contains(needle, autoescape=True),
            )
        )
    if side is not None:
        pq = pq.where(Patient.affected_side == side)
    patients = list(session.scalars(pq.order_by(Patient.id).limit(MAX_OVERVIEW)))
    ids = [p.id for p in patients]
    if not ids:
        return 0, []
    last_at = dict(
        session.execute(
            select(SessionRun.patient_id, func.max(SessionRun.started_at))
            .where(
                SessionRun.patient_id.in_(ids),
                SessionRun.kind == "therapy",
                SessionRun.started_at.is_not(None),
            )
            .group_by(SessionRun.patient_id)
        ).all()
    )
    last_status: dict[int, str] = {}
    if last_at:
        latest = (
            select(SessionRun.patient_id, func.max(SessionRun.started_at).label("at"))
            .where(
                SessionRun.patient_id.in_(ids),
                SessionRun.kind == "therapy",
                SessionRun.started_at.is_not(None),
            )
            .group_by(SessionRun.patient_id)
            .subquery()
        )
        for pid, st in session.execute(
            select(SessionRun.patient_id, SessionRun.status)
            .join(
                latest,
                (SessionRun.patient_id == latest.c.patient_id) & (SessionRun.started_at == latest.c.at),
            )
            .order_by(SessionRun.id)
        ):
            last_status[pid] = st  # the newest run's id wins a tie of start times
    since = now - dt.timedelta(days=ACTIVE_DAYS)
    recent = dict(
        session.execute(
            select(SessionRun.patient_id, func.count())
            .where(
                SessionRun.patient_id.in_(ids), SessionRun.kind == "therapy", SessionRun.started_at >= since
            )
            .group_by(SessionRun.patient_id)
        ).all()
    )
    booked = dict(
        session.execute(
            select(ScheduledSession.patient_id, func.min(ScheduledSession.starts_at))
            .where(
                ScheduledSession.patient_id.in_(ids),
                ScheduledSession.status == "scheduled",
                ScheduledSession.ends_at >= now,
            )
            .group_by(ScheduledSession.patient_id)
        ).all()
    )
    alarms = dict(
        session.execute(
            select(SafetyEvent.patient_id, func.count())
            .where(SafetyEvent.patient_id.in_(ids), SafetyEvent.acknowledged_at.is_(None))
            .group_by(SafetyEvent.patient_id)
        ).all()
    )
    rows = []
    for p in patients:
        n_alarms, n_recent, nxt = alarms.get(p.id, 0), recent.get(p.id, 0), booked.get(p.id)
        if n_alarms:
            state = "attention"
        elif p.id not in last_at:
            state = "new"
        elif n_recent or nxt is not None:
            state = "active"
        else:
            state = "inactive"
        if status is None or state == status:
            rows.append(
                PatientRow(p, last_at.get(p.id), last_status.get(p.id), nxt, n_recent, n_alarms, state)
            )
    far = dt.datetime.max.replace(tzinfo=dt.UTC)
    rows.sort(key=lambda r: (r.status != "attention", r.next_session_at or far, r.patient.code))
    return len(rows), rows[offset : offset + limit]
