"""Patients and their clinician-set limits, checked against the engineering caps when stored (LIM-4).

Visibility: a clinician reaches only their own patients, an admin all of them; a patient that the actor
may not see is reported exactly like one that does not exist (``NotFound``).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Select, bindparam, select
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.limits import Limits, check_limits
from sessions_db.models import SIDES, Clinician, Patient, utcnow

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
