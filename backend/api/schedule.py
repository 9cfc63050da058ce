"""``/api/schedule``: sessions booked on a station for a patient and a plan version (overlaps refused)."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated

from fastapi import APIRouter, Query, Response
from pydantic import TypeAdapter
from sqlalchemy.orm import Session

from backend.api.deps import ClinicalDep, NowDep, SessionDep, id_path
from backend.api.read_cache import Entry, scope
from backend.api.schemas import Day, ScheduledCreate, ScheduledPublic
from backend.auth import CurrentUser
from sessions_db import plans
from sessions_db import schedule as data
from sessions_db.errors import Invalid
from sessions_db.models import PlanVersion, ScheduledSession
from sessions_db.patients import get_patient

router = APIRouter(prefix="/api/schedule", tags=["schedule"])
ScheduledId = Annotated[int, id_path("scheduled session id")]
MAX_AHEAD = dt.timedelta(days=2 * 365)
SCHEDULE_JSON = TypeAdapter(list[ScheduledPublic])


def scheduled_public(
    s: ScheduledSession, db: Session, plan_version: tuple[int, int] | None = None
) -> ScheduledPublic:
    """``plan_version``: (plan id, version number) when the caller has them (a list's join)."""
    if plan_version is None:
        v = db.get(PlanVersion, s.plan_version_id)
        assert v is not None
        plan_version = (v.plan_id, v.version)
    return ScheduledPublic(
        id=s.id,
        patient_id=s.patient_id,
        plan_version_id=s.plan_version_id,
        plan_id=plan_version[0],
        version=plan_version[1],
        station=s.station,
        starts_at=s.starts_at,
        ends_at=s.ends_at,
        status=s.status,
        created_by=s.created_by,
    )


@router.get("", response_model=list[ScheduledPublic])
async def list_schedule(
    user: CurrentUser,
    clinical: ClinicalDep,
    day: Annotated[Day | None, Query(description="UTC day, YYYY-MM-DD")] = None,
    station: Annotated[str | None, Query(min_length=1, max_length=32)] = None,
    patient_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    include_cancelled: bool = False,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (in time order)")] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 500,
) -> Response:
    def build(db: Session) -> Entry:
        rows = data.list_scheduled_rows(
            db,
            user,
            day=day,
            station=station,
            patient_id=patient_id,
            include_cancelled=include_cancelled,
            offset=offset,
            limit=limit,
        )
        return Entry(SCHEDULE_JSON.dump_json([scheduled_public(s, db, (pl, v)) for s, pl, v in rows]))

    key = ("schedule", scope(user), day, station, patient_id, include_cancelled, offset, limit)
    return clinical.read_cache.read(key, build).response()


@router.post("", response_model=ScheduledPublic, status_code=201)
def create_scheduled(
    body: ScheduledCreate, user: CurrentUser, db: SessionDep, now: NowDep
) -> ScheduledPublic:
    patient = get_patient(db, user, body.patient_id, for_update=True)
    plan = plans.get_plan(db, user, body.plan_id)
    if plan.patient_id != patient.id:
        raise Invalid("plan_id", f"plan {plan.id} belongs to another patient")
    if body.starts_at > now + MAX_AHEAD:
        raise Invalid("starts_at", "starts_at is more than two years ahead")
    if body.version is not None:
        version = plans.get_version(db, plan, body.version)
    else:
        active = plans.active_version(db, plan)
        if active is None:
            raise Invalid("version", f"plan {plan.id} has no active version")
        version = active
    duration = body.duration_s
    if duration is None:
        duration = min(4 * 3600.0, math.ceil(plans.build_sequence(version.blocks).duration_s) + 60.0)
    s = data.create_scheduled(
        db,
        user,
        patient,
        version,
        station=body.station,
        starts_at=body.starts_at,
        duration_s=duration,
        now=now,
    )
    db.commit()
    return scheduled_public(s, db)


@router.get("/{scheduled_id}", response_model=ScheduledPublic)
async def get_scheduled(scheduled_id: ScheduledId, user: CurrentUser, db: SessionDep) -> ScheduledPublic:
    return scheduled_public(data.get_scheduled(db, user, scheduled_id), db)


@router.post("/{scheduled_id}/cancel", response_model=ScheduledPublic)
def cancel_scheduled(scheduled_id: ScheduledId, user: CurrentUser, db: SessionDep) -> ScheduledPublic:
    s = data.cancel_scheduled(db, user, data.get_scheduled(db, user, scheduled_id))
    db.commit()
    return scheduled_public(s, db)
