"""Typed request dependencies of the clinical API: the database session, the clock, the clinical state.

A request's database session is one transaction: write requests (POST/PUT/PATCH/DELETE) get a write
session (SQLite ``BEGIN IMMEDIATE``); handlers commit explicitly before they answer, so that what the
client sees acknowledged is on disk; anything not committed is rolled back when the request ends.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, Path, Request
from sqlalchemy.orm import Session

from sessions_db.db import Database

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

Clock = Callable[[], dt.datetime]
# Dependencies that do no I/O are ``async def`` so FastAPI does not hop to the threadpool for each of them
# (several hops per request cost more than the request's own queries).
MAX_ID = 2**31 - 1  # ids are 32-bit on PostgreSQL; larger path values answer 422, never a database error
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def system_clock() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass
class ClinicalState:
    """What the clinical API needs at run time (``app.state.clinical``)."""

    db: Database
    settings: Any
    station: str
    clock: Clock = system_clock
    limiter: Any = None  # backend.auth.LoginThrottle
    hash_gate: Any = None  # backend.auth.HashGate
    login_cache: Any = None
    read_cache: Any = None  # backend.api.read_cache.ReadCache
    writer: Any = None
    patient_links: Any = None  # backend.patient_screen.PatientLinks
    inactivity_s: float = 900.0
    extras: dict[str, Any] = field(default_factory=dict)

    def clock_now(self) -> dt.datetime:
        """The clock as it is now (tests swap ``clock`` on a running app)."""
        return self.clock()


async def get_clinical(request: Request) -> ClinicalState:
    return request.app.state.clinical


ClinicalDep = Annotated[ClinicalState, Depends(get_clinical)]


async def get_db(request: Request, clinical: ClinicalDep) -> AsyncIterator[Session]:
    # async: creating and closing a Session does no blocking I/O worth a threadpool hop (the queries
    # themselves run in the sync handlers, in the threadpool)
    session = clinical.db.write_session() if request.method in UNSAFE_METHODS else clinical.db.read_session()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


SessionDep = Annotated[Session, Depends(get_db)]


async def get_now(clinical: ClinicalDep) -> dt.datetime:
    return clinical.clock()


NowDep = Annotated[dt.datetime, Depends(get_now)]


async def get_engine(request: Request) -> EngineHandle | None:
    """The live engine handle (``app.state.engine``), or None when no engine runs in this process."""
    return getattr(request.app.state, "engine", None)


# The engine's protocol (backend.engine.contract) for the type checker; FastAPI does not validate a
# dependency's value, and importing the engine's package (numba kernels) is left to the lifespan.
if TYPE_CHECKING:
    EngineDep = Annotated[EngineHandle | None, Depends(get_engine)]
else:
    EngineDep = Annotated[Any, Depends(get_engine)]


def id_path(name: str) -> Any:
    return Path(ge=1, le=MAX_ID, description=f"{name} (1 to 2^31-1)")
