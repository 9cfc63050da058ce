"""Versioned therapy plans. A version is immutable once stored; every change is a new version, audited.

Blocks are stored as the JSON wire vocabulary of ``control_core.trajectories`` (docs/architecture.md) and
are validated by building the ``Sequence`` and checking it against the patient's limits before storing.
Status of a version: ``active`` (the one that is scheduled by default; one per plan), ``proposed`` (by the
progression rule, awaiting the clinician), ``superseded``, ``rejected``.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session, joinedload

from sessions_db import audit
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.limits import ACCEL_LIMIT_DEG_S2, MAX_PLAN_DURATION_S, Limits
from sessions_db.models import Clinician, Patient, Plan, PlanVersion
from sessions_db.patients import limits_of, visible


def build_sequence(blocks: list[dict[str, Any]]) -> Any:
    """The ``control_core.trajectories.Sequence`` of the stored blocks (``Invalid`` naming the block)."""
    from control_core.trajectories import Sequence, block_from_dict

    built = []
    for i, b in enumerate(blocks):
        try:
            built.append(block_from_dict(dict(b)))
        except (ValueError, TypeError, KeyError) as exc:
            raise Invalid(f"blocks[{i}]", f"blocks[{i}]: {exc}") from None
    if not built:
        raise Invalid("blocks", "a plan needs at least one block")
    try:
        return Sequence(tuple(built))
    except (ValueError, TypeError) as exc:
        raise Invalid("blocks", f"blocks: {exc}") from None


def validate_blocks(blocks: list[dict[str, Any]], limits: Limits) -> Any:
    seq = build_sequence(blocks)
    try:
        seq.validate(limits.theta_min_deg, limits.theta_max_deg, limits.speed_limit_deg_s, ACCEL_LIMIT_DEG_S2)
    except ValueError as exc:
        raise Invalid(
            "blocks",
            f"blocks: {exc} (patient limits {limits.theta_min_deg:g}..{limits.theta_max_deg:g}"
            f" deg, {limits.speed_limit_deg_s:g} deg/s)",
        ) from None
    duration = float(getattr(seq, "duration_s", 0.0) or 0.0)
    if duration > MAX_PLAN_DURATION_S:
        raise Invalid(
            "blocks", f"blocks: the plan lasts {duration:.0f} s, more than {MAX_PLAN_DURATION_S:.0f} s"
        )
    return seq


def _version_snapshot(v: PlanVersion) -> dict[str, Any]:
    return {
        "plan_id": v.plan_id,
        "version": v.version,
        "status": v.status,
        "blocks": v.blocks,
        "progression": v.progression,
        "note": v.note,
    }


# Hot path, built once; the versions come in the same query (a joined eager load costs a third of the
# separate "selectin" query the relationship uses elsewhere).
_PLAN = select(Plan).options(joinedload(Plan.versions)).where(Plan.id == bindparam("plid"))
_PLAN_OWN = (
    select(Plan)
    .options(joinedload(Plan.versions))
    .join(Patient, Plan.patient_id == Patient.id)
    .where(Plan.id == bindparam("plid"), Patient.clinician_id == bindparam("cid"))
)


def get_plan(session: Session, actor: Clinician, plan_id: int) -> Plan:
    q = _PLAN if actor.role == "admin" else _PLAN_OWN
    plan = session.scalars(q, {"plid": plan_id, "cid": actor.id}).unique().one_or_none()
    if plan is None:
        raise NotFound("plan_id", f"plan {plan_id} not found")
    return plan


def list_plans(
    session: Session, actor: Clinician, patient_id: int | None = None, *, offset: int = 0, limit: int = 500
) -> list[Plan]:
    pids = visible(actor).with_only_columns(Patient.id)
    q = select(Plan).where(Plan.patient_id.in_(pids)).order_by(Plan.id)
    if patient_id is not None:
        q = q.where(Plan.patient_id == patient_id)
    return list(session.scalars(q.offset(offset).limit(limit)))


def get_version(session: Session, plan: Plan, version: int) -> PlanVersion:
    v = session.scalar(
        select(PlanVersion).where(PlanVersion.plan_id == plan.id, PlanVersion.version == version)
    )
    if v is None:
        raise NotFound("version", f"plan {plan.id} has no version {version}")
    return v


def active_version(session: Session, plan: Plan) -> PlanVersion | None:
    return session.scalar(
        select(PlanVersion).where(PlanVersion.plan_id == plan.id, PlanVersion.status == "active")
    )


def create_plan(
    session: Session,
    actor: Clinician,
    patient: Patient,
    *,
    name: str,
    blocks: list[dict[str, Any]],
    progression: dict[str, Any] | None,
    note: str = "",
) -> Plan:
    seq = validate_blocks(blocks, limits_of(patient))
    blocks = [b.to_dict() for b in seq.blocks]  # canonical wire form, defaults filled in
    plan = Plan(patient_id=patient.id, name=name)
    session.add(plan)
    session.flush()
    audit.record(
        session,
        actor_id=actor.id,
        action="plan.create",
        entity="plan",
        entity_id=plan.id,
        new={"patient_id": patient.id, "name": name},
    )
    add_version(session, actor, plan, blocks=blocks, progression=progression, note=note, validate=False)
    return plan


def add_version(
    session: Session,
    actor: Clinician | None,
    plan: Plan,
    *,
    blocks: list[dict[str, Any]],
    progression: dict[str, Any] | None,
    note: str = "",
    status: str = "active",
    validate: bool = True,
) -> PlanVersion:
    if validate:
        patient = session.get(Patient, plan.patient_id)
        assert patient is not None
        blocks = [b.to_dict() for b in validate_blocks(blocks, limits_of(patient)).blocks]
    last = session.scalar(
        select(PlanVersion.version)
        .where(PlanVersion.plan_id == plan.id)
        .order_by(PlanVersion.version.desc())
        .limit(1)
    )
    if status == "active":
        _supersede_active(session, actor, plan)
    v = PlanVersion(
        plan_id=plan.id,
        version=(last or 0) + 1,
        status=status,
        blocks=blocks,
        progression=progression,
        note=note,
        created_by=actor.id if actor else None,
    )
    session.add(v)
    session.flush()
    audit.record(
        session,
        actor_id=actor.id if actor else None,
        action=f"plan_version.{status}",
        entity="plan_version",
        entity_id=v.id,
        new=_version_snapshot(v),
    )
    session.expire(plan, ["versions"])
    return v


def _supersede_active(session: Session, actor: Clinician | None, plan: Plan) -> None:
    current = active_version(session, plan)
    if current is not None:
        current.status = "superseded"
        audit.record(
            session,
            actor_id=actor.id if actor else None,
            action="plan_version.supersede",
            entity="plan_version",
            entity_id=current.id,
            old={"status": "active"},
            new={"status": "superseded"},
        )
        session.flush()


def decide_version(session: Session, actor: Clinician, plan: Plan, version: int, accept: bool) -> PlanVersion:
    """Accept (it becomes active) or reject a version that the progression rule proposed."""
    v = get_version(session, plan, version)
    if v.status != "proposed":
        raise Conflict("version", f"version {version} is {v.status}, not proposed")
    patient = session.get(Patient, plan.patient_id)
    assert patient is not None
    if accept:
        validate_blocks(v.blocks, limits_of(patient))  # the limits may have changed since the proposal
        _supersede_active(session, actor, plan)
    v.status = "active" if accept else "rejected"
    audit.record(
        session,
        actor_id=actor.id,
        action=f"plan_version.{'accept' if accept else 'reject'}",
        entity="plan_version",
        entity_id=v.id,
        old={"status": "proposed"},
        new={"status": v.status},
    )
    session.flush()
    session.expire(plan, ["versions"])
    return v
