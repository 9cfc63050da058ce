"""``/api/plans``: versioned plans of a patient, the preview and the progression rule."""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Response
from pydantic import TypeAdapter
from sqlalchemy.orm import Session

from backend.api.deps import ClinicalDep, SessionDep, id_path
from backend.api.read_cache import Entry, scope
from backend.api.schemas import (
    LimitsSource,
    PlanCreate,
    PlanPreviewRequest,
    PlanPublic,
    PlanUpdate,
    PlanVersionCreate,
    PlanVersionPublic,
    PreviewRequest,
    PreviewResponse,
    ProgressionDecision,
)
from backend.auth import CurrentUser
from sessions_db import audit
from sessions_db import plans as data
from sessions_db.errors import Invalid
from sessions_db.limits import (
    ACCEL_LIMIT_DEG_S2,
    MAX_PLAN_DURATION_S,
    PRESSURE_CAP_BAR,
    SPEED_CAP_DEG_S,
    THETA_MAX_CAP_DEG,
    THETA_MIN_CAP_DEG,
    Limits,
)
from sessions_db.models import Patient, Plan
from sessions_db.patients import get_patient, limits_of
from sessions_db.progression import evaluate

router = APIRouter(prefix="/api/plans", tags=["plans"])
PlanId = Annotated[int, id_path("plan id")]
Version = Annotated[int, id_path("version number")]
MAX_PREVIEW_POINTS = 20_000
PLAN_JSON = TypeAdapter(PlanPublic)


def _blocks(body_blocks: list[Any]) -> list[dict[str, Any]]:
    return [b.model_dump(exclude_none=True) for b in body_blocks]


def plan_public(plan: Plan) -> PlanPublic:
    active = next((v.version for v in plan.versions if v.status == "active"), None)
    return PlanPublic(
        id=plan.id,
        patient_id=plan.patient_id,
        name=plan.name,
        created_at=plan.created_at,
        active_version=active,
        versions=[PlanVersionPublic.model_validate(v) for v in plan.versions],
    )


@router.get("", response_model=list[PlanPublic])
def list_plans(
    user: CurrentUser,
    db: SessionDep,
    patient_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (oldest first)")] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> list[PlanPublic]:
    return [plan_public(p) for p in data.list_plans(db, user, patient_id, offset=offset, limit=limit)]


@router.post("", response_model=PlanPublic, status_code=201)
def create_plan(body: PlanCreate, user: CurrentUser, db: SessionDep) -> PlanPublic:
    patient = get_patient(db, user, body.patient_id)
    plan = data.create_plan(
        db,
        user,
        patient,
        name=body.name,
        blocks=_blocks(body.blocks),
        progression=body.progression.model_dump() if body.progression else None,
        note=body.note,
    )
    db.commit()
    db.refresh(plan)
    return plan_public(plan)


@router.get("/{plan_id}", response_model=PlanPublic)
async def get_plan(plan_id: PlanId, user: CurrentUser, clinical: ClinicalDep) -> Response:
    def build(db: Session) -> Entry:
        return Entry(PLAN_JSON.dump_json(plan_public(data.get_plan(db, user, plan_id))))

    return clinical.read_cache.read(("plan", plan_id, scope(user)), build).response()


@router.patch("/{plan_id}", response_model=PlanPublic)
def rename_plan(plan_id: PlanId, body: PlanUpdate, user: CurrentUser, db: SessionDep) -> PlanPublic:
    plan = data.get_plan(db, user, plan_id)
    if plan.name != body.name:
        audit.record(
            db,
            actor_id=user.id,
            action="plan.rename",
            entity="plan",
            entity_id=plan.id,
            old={"name": plan.name},
            new={"name": body.name},
        )
        plan.name = body.name
    db.commit()
    return plan_public(plan)


@router.post("/{plan_id}/versions", response_model=PlanVersionPublic, status_code=201)
def add_version(plan_id: PlanId, body: PlanVersionCreate, user: CurrentUser, db: SessionDep) -> Any:
    """A new active version (the previous one is superseded); edits of a proposal go this way too."""
    plan = data.get_plan(db, user, plan_id)
    v = data.add_version(
        db,
        user,
        plan,
        blocks=_blocks(body.blocks),
        progression=body.progression.model_dump() if body.progression else None,
        note=body.note,
    )
    db.commit()
    return v


@router.get("/{plan_id}/versions/{version}", response_model=PlanVersionPublic)
def get_version(plan_id: PlanId, version: Version, user: CurrentUser, db: SessionDep) -> Any:
    return data.get_version(db, data.get_plan(db, user, plan_id), version)


@router.post("/{plan_id}/versions/{version}/accept", response_model=PlanVersionPublic)
def accept_version(plan_id: PlanId, version: Version, user: CurrentUser, db: SessionDep) -> Any:
    v = data.decide_version(db, user, data.get_plan(db, user, plan_id), version, accept=True)
    db.commit()
    return v


@router.post("/{plan_id}/versions/{version}/reject", response_model=PlanVersionPublic)
def reject_version(plan_id: PlanId, version: Version, user: CurrentUser, db: SessionDep) -> Any:
    v = data.decide_version(db, user, data.get_plan(db, user, plan_id), version, accept=False)
    db.commit()
    return v


@router.post("/{plan_id}/progression", response_model=ProgressionDecision)
def run_progression(plan_id: PlanId, user: CurrentUser, db: SessionDep) -> ProgressionDecision:
    """Evaluate the active version's progression rule now (it also runs after every completed session)."""
    decision = evaluate(db, data.get_plan(db, user, plan_id))
    db.commit()
    proposed = PlanVersionPublic.model_validate(decision.proposed) if decision.proposed else None
    return ProgressionDecision(proposed=proposed, reason=decision.reason)


#: Without a patient an unsaved plan is checked against the device's engineering caps (LIM-4).
ENGINEERING_CAPS = Limits(THETA_MIN_CAP_DEG, THETA_MAX_CAP_DEG, SPEED_CAP_DEG_S, PRESSURE_CAP_BAR)
_AT_BLOCK = re.compile(r"^(?:ramp into )?block (\d+) \(\w+\): (?:(\w+)(\[\d+\])?=|peak (speed|acceleration))")


def problem_field(problem: str) -> str | None:
    """Where a ``Sequence.validate`` message points, as a body path: ``blocks[1].high_deg``,
    ``blocks[0].levels_deg[2]``, ``blocks[0].speed_limit_deg_s`` (a peak speed), ``blocks[0]``."""
    m = _AT_BLOCK.match(problem)
    if m is None:
        return problem.split("=", 1)[0] if re.match(r"^\w+=", problem) else None
    block, name, index, peak = m.groups()
    if name:
        return f"blocks[{block}].{name}{index or ''}"
    return f"blocks[{block}].speed_limit_deg_s" if peak == "speed" else f"blocks[{block}]"


def preview_of(
    blocks: list[dict[str, Any]], limits: Limits, dt_s: float, source: LimitsSource
) -> PreviewResponse:
    """Sample ``blocks`` (at most 20000 points) and check them against ``limits`` as storing them would.

    Blocks that do not build, or a plan longer than a session may last, are refused (``Invalid``: 422
    naming the field); a plan outside the limits is previewed with ``within_limits`` false and the first
    problem named (``problem``, ``problem_field``)."""
    seq = data.build_sequence(blocks)
    if seq.duration_s > MAX_PLAN_DURATION_S:
        raise Invalid(
            "blocks", f"blocks: the plan lasts {seq.duration_s:.0f} s, more than {MAX_PLAN_DURATION_S:.0f} s"
        )
    problem = None
    try:
        seq.validate(limits.theta_min_deg, limits.theta_max_deg, limits.speed_limit_deg_s, ACCEL_LIMIT_DEG_S2)
    except ValueError as exc:
        problem = str(exc)
    dt_s = max(dt_s, seq.duration_s / (MAX_PREVIEW_POINTS - 1))
    dt_s = math.ceil(dt_s * 1e6) / 1e6
    s = seq.sample(dt_s)
    lo, hi = seq.range_deg()
    return PreviewResponse(
        duration_s=seq.duration_s,
        dt_s=dt_s,
        t_s=np.round(s.t_s, 6).tolist(),
        theta_deg=np.round(s.theta_deg, 4).tolist(),
        dtheta_deg_s=np.round(s.dtheta_deg_s, 4).tolist(),
        block_index=s.block_index.tolist(),
        range_deg=[lo, hi],
        peak_speed_deg_s=seq.peak_speed_deg_s(),
        within_limits=problem is None,
        problem=problem,
        problem_field=problem_field(problem) if problem else None,
        patient_limits={
            "theta_min_deg": limits.theta_min_deg,
            "theta_max_deg": limits.theta_max_deg,
            "speed_limit_deg_s": limits.speed_limit_deg_s,
            "p_max_bar": limits.p_max_bar,
        },
        limits_source=source,
    )


@router.post("/preview", response_model=PreviewResponse)
def preview_unsaved(body: PlanPreviewRequest, user: CurrentUser, db: SessionDep) -> PreviewResponse:
    """Sampled θ_d(t) and speed of an unsaved plan body (as for ``POST /api/plans``), checked against the
    limits of ``patient_id`` (one of the caller's patients, else 404) or, without it, the engineering caps.
    Nothing is stored."""
    if body.patient_id is None:
        return preview_of(_blocks(body.blocks), ENGINEERING_CAPS, body.dt_s, "engineering_caps")
    patient = get_patient(db, user, body.patient_id)
    return preview_of(_blocks(body.blocks), limits_of(patient), body.dt_s, "patient")


@router.post("/{plan_id}/preview", response_model=PreviewResponse)
def preview(plan_id: PlanId, body: PreviewRequest, user: CurrentUser, db: SessionDep) -> PreviewResponse:
    """Sampled θ_d(t) and speed of a stored version (or of unsaved ``blocks``), checked against the patient's limits."""
    plan = data.get_plan(db, user, plan_id)
    patient = db.get(Patient, plan.patient_id)
    assert patient is not None
    if body.blocks is not None:
        blocks = _blocks(body.blocks)
    elif body.version is not None:
        blocks = data.get_version(db, plan, body.version).blocks
    else:
        v = data.active_version(db, plan)
        if v is None:
            raise Invalid("version", "the plan has no active version: give version or blocks")
        blocks = v.blocks
    return preview_of(blocks, limits_of(patient), body.dt_s, "patient")
