"""``/api/events``: safety events and alarms of the caller's patients; acknowledgement is audited (LOG-2)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import or_, select

from backend.api.deps import NowDep, SessionDep, id_path
from backend.api.schemas import SafetyEventPublic
from backend.auth import CurrentUser
from sessions_db import runs
from sessions_db.errors import NotFound
from sessions_db.models import Patient, SafetyEvent
from sessions_db.patients import visible

router = APIRouter(prefix="/api/events", tags=["events"])
EventId = Annotated[int, id_path("safety event id")]


def _visible_events(user):  # noqa: ANN001, ANN202
    """Events of the caller's patients, and the station's own (no patient: an e-stop between sessions)."""
    pids = visible(user).with_only_columns(Patient.id)
    q = select(SafetyEvent)
    if user.role == "admin":
        return q
    return q.where(or_(SafetyEvent.patient_id.in_(pids), SafetyEvent.patient_id.is_(None)))


@router.get("", response_model=list[SafetyEventPublic])
def list_events(
    user: CurrentUser,
    db: SessionDep,
    unacknowledged: bool = False,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (newest first)")] = 0,
) -> list[SafetyEvent]:
    q = _visible_events(user)
    if unacknowledged:
        q = q.where(SafetyEvent.acknowledged_at.is_(None))
    q = q.order_by(SafetyEvent.at.desc(), SafetyEvent.id.desc()).offset(offset).limit(limit)
    return list(db.scalars(q))


@router.post("/{event_id}/ack", response_model=SafetyEventPublic)
def acknowledge(event_id: EventId, user: CurrentUser, db: SessionDep, now: NowDep) -> SafetyEvent:
    ev = db.scalar(_visible_events(user).where(SafetyEvent.id == event_id))
    if ev is None:
        raise NotFound("event_id", f"safety event {event_id} not found")
    runs.acknowledge_event(db, user, ev, now)
    db.commit()
    return ev
