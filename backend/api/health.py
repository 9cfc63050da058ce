"""``/api/health`` (no authentication) and ``/api/audit`` (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from sqlalchemy import select

from backend.api.deps import ClinicalDep, EngineDep, SessionDep
from backend.api.schemas import AuditPublic, Health
from backend.auth import AdminUser
from sessions_db.models import AuditLog

router = APIRouter(tags=["health"])


@router.get(
    "/api/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "a dependency is down (the database, the engine)"}},
)
async def health(clinical: ClinicalDep, engine: EngineDep, response: Response) -> Health:
    """200 while the database answers and the engine reports its state; 503 otherwise (a load balancer
    or a monitor takes the station out), with the same body naming what is down."""
    try:
        clinical.db.ping()
        database = "ok"
    except Exception as exc:  # noqa: BLE001 - health reports, it does not fail
        database = f"error: {type(exc).__name__}"
    state = None
    if engine is not None:
        try:
            state = str(engine.progress().state)
        except Exception:  # noqa: BLE001
            state = "unknown"
    w = clinical.writer
    telemetry = None
    if w is not None:  # the writer's own counters (bench: CPU share of the telemetry path)
        telemetry = {
            "chunks": w.chunks_written,
            "samples": w.samples_written,
            "bytes": w.bytes_written,
            "cpu_s": round(w.cpu_s, 6),
            "dropped": w.chunks_dropped,
            "errors": w.errors,
        }
    ok = database == "ok" and state != "unknown"  # None: an app built without the engine (tools)
    if not ok:
        response.status_code = 503
    return Health(
        status="ok" if ok else "degraded",
        database=database,
        engine=state,
        station=clinical.station,
        telemetry=telemetry,
    )


@router.get("/api/audit", response_model=list[AuditPublic], tags=["audit"])
def audit_log(
    admin: AdminUser,
    db: SessionDep,
    entity: Annotated[str | None, Query(min_length=1, max_length=32)] = None,
    entity_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[AuditLog]:
    q = select(AuditLog)
    if entity is not None:
        q = q.where(AuditLog.entity == entity)
    if entity_id is not None:
        q = q.where(AuditLog.entity_id == entity_id)
    return list(db.scalars(q.order_by(AuditLog.id.desc()).limit(limit)))
