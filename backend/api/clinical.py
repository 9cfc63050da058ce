"""Wiring of the clinical part of the server: database, routers, telemetry writer.

``backend.app.create_app`` calls, in its lifespan (docs/architecture.md, App factory)::

    clinical.start_database(app, settings)      # 1. migrations, crash recovery ("interrupted" runs)
    ... the engine starts (app.state.engine) ...
    clinical.attach_engine(app, engine)         # 3. telemetry writer thread + session listener
    ...
    clinical.detach_engine(app)                 # reverse order on shutdown
    clinical.stop_database(app)

and ``clinical.install(app)`` once when it builds the app (routers and error handlers).
:func:`create_clinical_app` is the same wiring without the engine's own routes (tests, tools).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI

from backend.api import (
    assessments,
    calibrations,
    clinicians,
    events,
    health,
    login,
    middleware,
    notes,
    patient_view,
    patients,
    plans,
    progress,
    runs,
    schedule,
)
from backend.api.deps import ClinicalState, Clock, system_clock
from backend.api.read_cache import ReadCache
from backend.api.routing import add_routes
from backend.auth import HashGate, LoginCache, LoginThrottle
from backend.patient_screen import PatientLinks
from sessions_db.db import Database
from sessions_db.outcomes import recover_interrupted
from sessions_db.writer import TelemetryWriter

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

log = logging.getLogger("rehab.clinical")
# Most-read first: routes match in the order they were added.
ROUTERS = (
    health,
    runs,
    patients,
    progress,
    schedule,
    plans,
    events,
    login,
    clinicians,
    notes,
    calibrations,
    patient_view,
    assessments,
)


def install(app: FastAPI) -> None:
    """Add the clinical routers to ``app`` (the error handlers: ``backend.api.middleware.install``)."""
    for module in ROUTERS:
        add_routes(app, module.router)


def start_database(app: FastAPI, settings: Any, *, clock: Clock | None = None) -> ClinicalState:
    """Open the database, apply the migrations, mark runs a crash left running as interrupted."""
    db = Database(settings.sqlalchemy_url())
    db.upgrade()
    station = getattr(settings, "station", "station-1")
    with db.transaction() as s:
        recovered = recover_interrupted(s, station)
    if recovered:
        log.warning("marked %d run(s) interrupted after a restart: %s", len(recovered), recovered)
    state = ClinicalState(
        db=db,
        settings=settings,
        station=station,
        clock=clock or system_clock,
        limiter=LoginThrottle(),
        hash_gate=HashGate(int(getattr(settings, "login_hash_concurrency", 1))),
        login_cache=LoginCache(),
        read_cache=ReadCache(db.data_version, db.read_session),
        inactivity_s=float(settings.inactivity_logout_min) * 60.0,
        patient_links=PatientLinks(),
    )
    state.extras["recovered_runs"] = recovered
    app.state.clinical = state
    return state


def attach_engine(app: FastAPI, engine: EngineHandle) -> TelemetryWriter:
    """Start the telemetry writer on ``engine.telemetry`` and listen for session outcomes and alarms."""
    from backend.calibrator import Calibrator

    state: ClinicalState = app.state.clinical
    calibrator = Calibrator(state.db, state.station, state.clock_now)
    writer = TelemetryWriter(
        state.db, engine.telemetry, station=state.station, on_outcome_applied=calibrator.notify
    )
    engine.add_session_listener(writer.on_outcome)
    engine.add_alarm_listener(writer.on_alarm)
    calibrator.start()
    writer.start()
    state.writer = writer
    state.extras["calibrator"] = calibrator
    return writer


def detach_engine(app: FastAPI) -> None:
    state: ClinicalState | None = getattr(app.state, "clinical", None)
    if state is not None and state.writer is not None:
        state.writer.stop()
        state.writer = None
    calibrator = state.extras.pop("calibrator", None) if state is not None else None
    if calibrator is not None:
        calibrator.stop()


def stop_database(app: FastAPI) -> None:
    state: ClinicalState | None = getattr(app.state, "clinical", None)
    if state is not None:
        state.db.dispose()


def audit_engine_command(
    app: FastAPI, action: str, *, actor_id: int | None = None, detail: dict[str, Any] | None = None
) -> None:
    """LOG-2 for the engine's routes: record ``engine.<action>`` (stop, estop, rearm, ...) in the audit log.

    A no-op when the clinical layer is not running (``clinical=False``). ``detail`` must hold no secrets
    and no patient identifiers (LOG-3).
    """
    from sessions_db import audit

    state: ClinicalState | None = getattr(app.state, "clinical", None)
    if state is None:
        return
    with state.db.transaction() as s:
        audit.record(
            s,
            actor_id=actor_id,
            action=f"engine.{action}",
            entity="engine",
            entity_id=None,
            new=detail or {},
            at=state.clock(),
        )


def create_clinical_app(
    settings: Any,
    *,
    engine_factory: Callable[[], EngineHandle] | None = None,
    clock: Clock | None = None,
) -> FastAPI:
    """The clinical API alone (with an optional engine): for tests and tools."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        start_database(app, settings, clock=clock)
        engine = engine_factory() if engine_factory else None
        app.state.engine = engine
        if engine is not None:
            engine.start()
            attach_engine(app, engine)
        try:
            yield
        finally:
            detach_engine(app)
            if engine is not None:
                engine.stop()
            stop_database(app)

    app = FastAPI(title="rehab clinical API", lifespan=lifespan)
    app.state.settings = settings
    install(app)
    middleware.install(app, settings)
    return app
