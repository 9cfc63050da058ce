"""Scheduled sessions: a time slot on a station for a patient and a plan version; overlaps are refused.

Which booked sessions hold their slot (docs/data.md, "Schedule: which sessions hold their slot"): one not
started yet (``scheduled``), one whose run is running, and one whose run ``completed`` (the session took
place: the slot stays in the record as used). A ``cancelled`` session, and one whose run ended without
the session taking place (``aborted``, ``stopped``, ``stopped_by_safety``, ``interrupted``), free the slot
for a re-booking; the session and its run stay as they are, for the record.
"""

from __future__ import annotations

import datetime as dt
import zlib
from typing import Any

from sqlalchemy import and_, bindparam, exists, or_, select, text
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.models import Clinician, Patient, PlanVersion, ScheduledSession, SessionRun, utcnow
from sessions_db.patients import visible

#: Run outcomes of a session that did not take place: its slot is free for a re-booking.
SLOT_FREEING_RUN_STATUSES = ("aborted", "stopped", "stopped_by_safety", "interrupted")
MAX_AHEAD = dt.timedelta(days=2 * 365)
MAX_DURATION_S = 4 * 3600.0


def _snapshot(s: ScheduledSession) -> dict[str, object]:
    return {
        "patient_id": s.patient_id,
        "plan_version_id": s.plan_version_id,
        "station": s.station,
        "starts_at": s.starts_at,
        "ends_at": s.ends_at,
        "status": s.status,
    }


def holds_slot() -> Any:
    """SQL condition: this scheduled session still holds its slot (module docstring)."""
    ended_unfinished = exists().where(
        SessionRun.scheduled_session_id == ScheduledSession.id,
        SessionRun.status.in_(SLOT_FREEING_RUN_STATUSES),
    )
    return or_(
        ScheduledSession.status == "scheduled",
        and_(ScheduledSession.status == "started", ~ended_unfinished),
    )


def _slot_state(session: Session, s: ScheduledSession) -> str:
    """How a slot-holding session holds it, for the 409 message: booked, running or completed."""
    if s.status != "started":
        return "booked"
    status = session.scalar(
        select(SessionRun.status)
        .where(SessionRun.scheduled_session_id == s.id)
        .order_by(SessionRun.id.desc())
    )
    return {"running": "running now", "completed": "completed"}.get(str(status), "started")


def get_scheduled(session: Session, actor: Clinician, scheduled_id: int) -> ScheduledSession:
    pids = visible(actor).with_only_columns(Patient.id)
    s = session.scalar(
        select(ScheduledSession).where(
            ScheduledSession.id == scheduled_id, ScheduledSession.patient_id.in_(pids)
        )
    )
    if s is None:
        raise NotFound("scheduled_session_id", f"scheduled session {scheduled_id} not found")
    return s


def create_scheduled(
    session: Session,
    actor: Clinician | None,
    patient: Patient,
    plan_version: PlanVersion,
    *,
    station: str,
    starts_at: dt.datetime,
    duration_s: float,
    now: dt.datetime | None = None,
    allow_past: bool = False,
) -> ScheduledSession:
    now = now or utcnow()
    if starts_at.tzinfo is None:
        raise Invalid("starts_at", "starts_at must carry a time zone (e.g. 2026-01-05T09:00:00Z)")
    if not allow_past and starts_at < now - dt.timedelta(minutes=1):
        raise Invalid("starts_at", f"starts_at={starts_at.isoformat()} is in the past")
    if starts_at > now + MAX_AHEAD:
        raise Invalid("starts_at", "starts_at is more than two years ahead")
    if not 0 < duration_s <= MAX_DURATION_S:
        raise Invalid("duration_s", f"duration_s={duration_s:g} is outside (0, {MAX_DURATION_S:g}] s")
    if plan_version.plan.patient_id != patient.id:
        raise Invalid("plan_version", "the plan version belongs to another patient")
    if plan_version.status not in ("active", "superseded"):
        raise Invalid("plan_version", f"plan version {plan_version.version} is {plan_version.status}")
    ends_at = starts_at + dt.timedelta(seconds=duration_s)
    if (
        session.get_bind().dialect.name == "postgresql"
    ):  # stations sharing one database: serialise per station
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": zlib.crc32(station.encode())})
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": -patient.id})
    clash = session.scalar(
        select(ScheduledSession)
        .where(
            holds_slot(),
            or_(ScheduledSession.station == station, ScheduledSession.patient_id == patient.id),
            ScheduledSession.starts_at < ends_at,
            ScheduledSession.ends_at > starts_at,
        )
        .order_by(ScheduledSession.starts_at, ScheduledSession.id)
        .limit(1)
    )
    if clash is not None:
        what = "station" if clash.station == station else "patient_id"
        state = _slot_state(session, clash)
        hint = " (a completed session keeps its slot)" if state == "completed" else ""
        raise Conflict(
            what,
            f"overlaps scheduled session {clash.id} ({clash.starts_at.isoformat()} - "
            f"{clash.ends_at.isoformat()}, {state}) on the same "
            f"{'station' if what == 'station' else 'patient'}{hint}",
        )
    s = ScheduledSession(
        patient_id=patient.id,
        plan_version_id=plan_version.id,
        station=station,
        starts_at=starts_at,
        ends_at=ends_at,
        status="scheduled",
        created_by=actor.id if actor else None,
    )
    session.add(s)
    session.flush()
    audit.record(
        session,
        actor_id=actor.id if actor else None,
        action="schedule.create",
        entity="scheduled_session",
        entity_id=s.id,
        new=_snapshot(s),
    )
    return s


def list_scheduled(session: Session, actor: Clinician, **filters: Any) -> list[ScheduledSession]:
    """The scheduled sessions of :func:`list_scheduled_rows` (same filters), without the plan columns."""
    return [r[0] for r in list_scheduled_rows(session, actor, **filters)]


def list_scheduled_rows(
    session: Session,
    actor: Clinician,
    *,
    day: dt.date | None = None,
    station: str | None = None,
    patient_id: int | None = None,
    include_cancelled: bool = False,
    limit: int = 500,
    offset: int = 0,
) -> list[tuple[ScheduledSession, int, int]]:
    """``(scheduled session, plan id, plan version number)`` in time order, in one query."""
    key = (
        actor.role == "admin",
        day is not None,
        station is not None,
        patient_id is not None,
        include_cancelled,
    )
    q = _LIST_STATEMENTS.get(key)
    if q is None:
        q = _LIST_STATEMENTS[key] = _list_statement(*key)
    start = dt.datetime.combine(day, dt.time(0), tzinfo=dt.UTC) if day is not None else None
    params = {
        "cid": actor.id,
        "day0": start,
        "day1": start + dt.timedelta(days=1) if start is not None else None,
        "station": station,
        "pid": patient_id,
        "limit": limit,
        "offset": offset,
    }
    return [(r[0], r[1], r[2]) for r in session.execute(q, params)]


# One statement per combination of filters, built once: building a statement costs more than running it.
_LIST_STATEMENTS: dict[tuple[bool, ...], Any] = {}


def _list_statement(
    admin: bool, by_day: bool, by_station: bool, by_patient: bool, with_cancelled: bool
) -> Any:
    q = select(ScheduledSession, PlanVersion.plan_id, PlanVersion.version).join(
        PlanVersion, PlanVersion.id == ScheduledSession.plan_version_id
    )
    if not admin:
        own = select(Patient.id).where(Patient.clinician_id == bindparam("cid"))
        q = q.where(ScheduledSession.patient_id.in_(own))
    if by_day:
        q = q.where(
            ScheduledSession.starts_at >= bindparam("day0"), ScheduledSession.starts_at < bindparam("day1")
        )
    if by_station:
        q = q.where(ScheduledSession.station == bindparam("station"))
    if by_patient:
        q = q.where(ScheduledSession.patient_id == bindparam("pid"))
    if not with_cancelled:
        q = q.where(ScheduledSession.status != "cancelled")
    return (
        q.order_by(ScheduledSession.starts_at, ScheduledSession.id)
        .offset(bindparam("offset"))
        .limit(bindparam("limit"))
    )


def cancel_scheduled(session: Session, actor: Clinician, s: ScheduledSession) -> ScheduledSession:
    if s.status != "scheduled":
        raise Conflict("status", f"scheduled session {s.id} is {s.status} and cannot be cancelled")
    s.status = "cancelled"
    audit.record(
        session,
        actor_id=actor.id,
        action="schedule.cancel",
        entity="scheduled_session",
        entity_id=s.id,
        old={"status": "scheduled"},
        new={"status": "cancelled"},
    )
    return s
