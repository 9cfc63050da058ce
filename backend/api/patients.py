"""``/api/patients``: a clinician reaches only their own patients (admin all); anything else is 404.

Limits above the device's engineering caps are refused with 422 naming the field, and the refusal is
audited in its own transaction (LIM-4) since the change itself is rolled back.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from pydantic import TypeAdapter
from sqlalchemy.orm import Session

from backend.api.deps import ClinicalDep, NowDep, SessionDep, id_path
from backend.api.read_cache import Entry, scope
from backend.api.schemas import (
    PatientCreate,
    PatientOverview,
    PatientPublic,
    PatientRowPublic,
    PatientUpdate,
    SafetyEventPublic,
)
from backend.auth import CurrentUser
from sessions_db import audit
from sessions_db import patients as data
from sessions_db.limits import LimitRefused
from sessions_db.models import Clinician, Patient, SafetyEvent

router = APIRouter(prefix="/api/patients", tags=["patients"])
PatientId = Annotated[int, id_path("patient id")]
PATIENT_JSON = TypeAdapter(PatientPublic)


def audit_refusal(
    clinical: Any, actor: Clinician, exc: LimitRefused, patient_id: int | None, now: Any
) -> None:
    with clinical.db.transaction() as s:
        audit.record(
            s,
            actor_id=actor.id,
            action="limits.refused",
            entity="patient",
            entity_id=patient_id,
            new={"field": exc.field, "value": exc.value, "reason": "above engineering cap"},
            at=now,
        )


@router.get("", response_model=list[PatientPublic])
async def list_patients(
    user: CurrentUser,
    db: SessionDep,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> list[Patient]:
    return data.list_patients(db, user, offset=offset, limit=limit)


@router.get("/overview", response_model=PatientOverview)
def patient_overview(
    user: CurrentUser,
    db: SessionDep,
    now: NowDep,
    q: Annotated[
        str | None, Query(min_length=1, max_length=100, description="part of the code or name")
    ] = None,
    status: Annotated[Literal["attention", "new", "active", "inactive"] | None, Query()] = None,
    side: Annotated[Literal["left", "right"] | None, Query()] = None,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> PatientOverview:
    """The patient list: each patient with their last and next session and status, those needing
    attention first, then by their next session; filtered by text, status and affected side."""
    total, rows = data.overview(db, user, now, q=q, status=status, side=side, offset=offset, limit=limit)
    return PatientOverview(total=total, items=[PatientRowPublic.model_validate(r) for r in rows])


@router.post("", response_model=PatientPublic, status_code=201)
def create_patient(
    body: PatientCreate, user: CurrentUser, db: SessionDep, clinical: ClinicalDep, now: NowDep
) -> Patient:
    try:
        p = data.create_patient(db, user, body.model_dump())
    except LimitRefused as exc:
        db.rollback()
        audit_refusal(clinical, user, exc, None, now)
        raise
    db.commit()
    return p


@router.get("/{patient_id}", response_model=PatientPublic)
async def get_patient(patient_id: PatientId, user: CurrentUser, clinical: ClinicalDep) -> Response:
    def build(db: Session) -> Entry:
        return Entry(
            PATIENT_JSON.dump_json(PatientPublic.model_validate(data.get_patient(db, user, patient_id)))
        )

    return clinical.read_cache.read(("patient", patient_id, scope(user)), build).response()


@router.patch("/{patient_id}", response_model=PatientPublic)
def update_patient(
    patient_id: PatientId,
    body: PatientUpdate,
    user: CurrentUser,
    db: SessionDep,
    clinical: ClinicalDep,
    now: NowDep,
) -> Patient:
    p = data.get_patient(db, user, patient_id, for_update=True)
    try:
        data.update_patient(db, user, p, body.model_dump(exclude_unset=True, exclude_none=True))
    except LimitRefused as exc:
        db.rollback()
        audit_refusal(clinical, user, exc, patient_id, now)
        raise
    db.commit()
    return p


@router.get("/{patient_id}/events", response_model=list[SafetyEventPublic])
def patient_events(
    patient_id: PatientId,
    user: CurrentUser,
    db: SessionDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (newest first)")] = 0,
) -> list[SafetyEvent]:
    from sqlalchemy import select

    data.get_patient(db, user, patient_id)
    q = (
        select(SafetyEvent)
        .where(SafetyEvent.patient_id == patient_id)
        .order_by(SafetyEvent.at.desc(), SafetyEvent.id.desc())
        .offset(offset)
        .limit(limit)
    )
    return list(db.scalars(q))
