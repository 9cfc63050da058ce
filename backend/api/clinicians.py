"""``/api/clinicians``: staff accounts (admin only)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter

from backend.api.deps import ClinicalDep, SessionDep, id_path
from backend.api.schemas import ClinicianCreate, ClinicianPublic, ClinicianUpdate
from backend.auth import AdminUser, hash_password
from sessions_db import clinicians as data
from sessions_db.models import Clinician

router = APIRouter(prefix="/api/clinicians", tags=["clinicians"])
ClinicianId = Annotated[int, id_path("clinician id")]


@router.get("", response_model=list[ClinicianPublic])
def list_clinicians(admin: AdminUser, db: SessionDep) -> list[Clinician]:
    return data.list_clinicians(db)


@router.post("", response_model=ClinicianPublic, status_code=201)
def create_clinician(body: ClinicianCreate, admin: AdminUser, db: SessionDep) -> Clinician:
    c = data.create_clinician(
        db,
        username=body.username,
        display_name=body.display_name,
        password_hash=hash_password(body.password),
        role=body.role,
        actor_id=admin.id,
    )
    db.commit()
    return c


@router.get("/{clinician_id}", response_model=ClinicianPublic)
def get_clinician(clinician_id: ClinicianId, admin: AdminUser, db: SessionDep) -> Clinician:
    return data.get_clinician(db, clinician_id)


@router.patch("/{clinician_id}", response_model=ClinicianPublic)
def update_clinician(
    clinician_id: ClinicianId, body: ClinicianUpdate, admin: AdminUser, db: SessionDep, clinical: ClinicalDep
) -> Clinician:
    c = data.get_clinician(db, clinician_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if "password" in changes:
        changes["password_hash"] = hash_password(changes.pop("password"))
    data.update_clinician(db, c, changes, actor_id=admin.id)
    db.commit()
    clinical.login_cache.clear()  # a role change, deactivation or new password applies at once
    return c
