"""``/api/health`` (no authentication) and ``/api/audit`` (admin)."""

from __future__ import annotations

import shutil
import time
from typing import Annotated

from fastapi import APIRouter, Query, Response
from sqlalchemy import select

from backend.api.deps import ClinicalDep, ClinicalState, EngineDep, SessionDep
from backend.api.schemas import AuditPublic, Health, StorageHealth, UtcTime
from backend.auth import AdminUser
from sessions_db.models import AuditLog

router = APIRouter(tags=["health"])


#: Below this much free space beside the SQLite file, the station reports that it cannot record: a 30-min
#: session's telemetry is ~20 MB.
MIN_FREE_BYTES = 64 * 1024 * 1024


def storage_health(clinical: ClinicalState) -> StorageHealth:
    """Whether the clinical record can be written: the telemetry writer's last attempt, and the free
    space beside the SQLite file (a full disk at start-up is seen before the first write fails)."""
    w = clinical.writer
    error = getattr(w, "failing", None) if w is not None else None
    since = getattr(w, "failing_since", None) if w is not None else None
    chunks, outcomes = getattr(w, "pending", (0, 0)) if w is not None else (0, 0)
    free = None
    path = clinical.db.sqlite_path()
    if path is not None:
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError as exc:
            error = error or f"the database directory cannot be read: {exc.strerror}"
        else:
            if free < MIN_FREE_BYTES and error is None:
                error = f"only {free // (1024 * 1024)} MiB free for the database (at least {MIN_FREE_BYTES // (1024 * 1024)} needed)"
    return StorageHealth(
        ok=error is None,
        error=error,
        failing_for_s=round(time.monotonic() - since, 1) if since is not None else None,
        pending_chunks=chunks,
        pending_outcomes=outcomes,
        free_bytes=free,
    )


@router.get(
    "/api/health",
    response_model=Health,
    responses={
        503: {
            "model": Health,
            "description": "a dependency is down: the database, storage or the engine (the body names it)",
        }
    },
)
async def health(clinical: ClinicalDep, engine: EngineDep, response: Response) -> Health:
    """200 while the database answers, the record can be written and the engine reports its state; 503
    otherwise (a load balancer or a monitor takes the station out), with the same body naming what is
    down."""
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
    storage = storage_health(clinical)
    # "unknown": the engine does not answer; None: an app built without the engine (tools)
    ok = database == "ok" and storage.ok and state != "unknown"
    if not ok:
        response.status_code = 503
    return Health(
        status="ok" if ok else "degraded",
        database=database,
        engine=state,
        station=clinical.station,
        telemetry=telemetry,
        storage=storage,
    )


@router.get("/api/audit", response_model=list[AuditPublic], tags=["audit"])
def audit_log(
    admin: AdminUser,
    db: SessionDep,
    entity: Annotated[str | None, Query(min_length=1, max_length=32)] = None,
    entity_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    action: Annotated[str | None, Query(min_length=1, max_length=64, description="e.g. auth.login")] = None,
    since: Annotated[
        UtcTime | None, Query(description="at or after this time (ISO 8601 with offset)")
    ] = None,
    until: Annotated[UtcTime | None, Query(description="before this time (ISO 8601 with offset)")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
    offset: Annotated[int, Query(ge=0, le=100_000_000, description="rows to skip (newest first)")] = 0,
) -> list[AuditLog]:
    """The audit log, newest first, a page at a time (``offset`` + ``limit``), filtered by record, action
    and time."""
    q = select(AuditLog)
    if entity is not None:
        q = q.where(AuditLog.entity == entity)
    if entity_id is not None:
        q = q.where(AuditLog.entity_id == entity_id)
    if action is not None:
        q = q.where(AuditLog.action == action)
    if since is not None:
        q = q.where(AuditLog.at >= since)
    if until is not None:
        q = q.where(AuditLog.at < until)
    return list(db.scalars(q.order_by(AuditLog.id.desc()).offset(offset).limit(limit)))
