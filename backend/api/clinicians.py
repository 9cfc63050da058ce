"""``/api/clinicians``: staff accounts (admin only)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from backend.api.deps import ClinicalDep, SessionDep, id_path
from backend.api.schemas import ClinicianCreate, ClinicianPublic, ClinicianUpdate
from backend.auth import AdminUser, hash_password, password_problem
from sessions_db import clinicians as data
from sessions_db.errors import Invalid
from sessions_db.models import Clinician

router = APIRouter(prefix="/api/clinicians", tags=["clinicians"])
ClinicianId = Annotated[int, id_path("clinician id")]


@router.get("", response_model=list[ClinicianPublic])
def list_clinicians(
    admin: AdminUser,
    db: SessionDep,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (oldest first)")] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> list[Clinician]:
    return data.list_clinicians(db, offset=offset, limit=limit)


@router.post("", response_model=ClinicianPublic, status_code=201)
def create_clinician(body: ClinicianCreate, admin: AdminUser, db: SessionDep) -> Clinician:
    problem = password_problem(body.password, body.username)
    if problem is not None:
        raise Invalid("password", problem)
    password_hash = hash_password(body.password)  # before the transaction's first statement
    c = data.create_clinician(
        db,
        username=body.username,
        display_name=body.display_name,
        password_hash=password_hash,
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
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if "password" in changes:
        with clinical.db.read_session() as s:  # the user name, without opening the write transaction yet
            username = data.get_clinician(s, clinician_id).username
        problem = password_problem(changes["password"], username)
        if problem is not None:
            raise Invalid("password", problem)
        changes["password_hash"] = hash_password(changes.pop("password"))  # no database lock held here
    c = data.get_clinician(db, clinician_id)
    data.update_clinician(db, c, changes, actor_id=admin.id)
    db.commit()
    clinical.login_cache.clear()  # a role change, deactivation or new password applies at once
    return c
