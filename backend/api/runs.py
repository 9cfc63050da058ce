"""``/api/runs``: start a scheduled session on this station's engine, stop it, follow it, get its data."""

from __future__ import annotations

import csv
import datetime as dt
import io
from collections.abc import Iterator
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.responses import StreamingResponse
from pydantic import TypeAdapter
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.api.deps import ClinicalDep, EngineDep, NowDep, SessionDep, id_path
from backend.api.health import storage_health
from backend.api.read_cache import Entry, json_response, scope
from backend.api.schemas import BlockMetricPublic, RunCreate, RunPublic, RunStop
from backend.auth import CurrentUser
from sessions_db import audit, calibrations
from sessions_db import runs as data
from sessions_db.errors import Conflict
from sessions_db.models import BlockMetric, Patient, PlanVersion, SessionRun, TelemetryChunkRow
from sessions_db.outcomes import weights_from_bytes
from sessions_db.plans import build_sequence
from sessions_db.schedule import get_scheduled
from sessions_db.telemetry import decode_chunk

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

router = APIRouter(prefix="/api/runs", tags=["runs"])
RunId = Annotated[int, id_path("session run id")]
RUN_JSON = TypeAdapter(RunPublic)
EARLY_START_MIN = 15.0  # the setting's default (backend.settings.Settings.early_start_min)


def _live(engine: EngineHandle | None, run: SessionRun) -> dict[str, Any] | None:
    if engine is None or run.status != "running":
        return None
    try:
        now = engine.progress()
    except Exception:  # noqa: BLE001 - a status read must not fail because the engine is busy or gone
        return None
    if str(now.run_id) != str(run.id):
        return None
    return {k: getattr(now, k) for k in ("state", "t_s", "plan_t_s", "block_index", "repetition")}


def run_public(run: SessionRun, engine: EngineHandle | None = None) -> RunPublic:
    out = RunPublic.model_validate(run)
    out.live = _live(engine, run)
    return out


@router.get("", response_model=list[RunPublic])
def list_runs(
    user: CurrentUser,
    db: SessionDep,
    patient_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="rows to skip (newest first)")] = 0,
) -> list[RunPublic]:
    rows = data.list_runs(db, user, patient_id=patient_id, limit=limit, offset=offset)
    return [run_public(r) for r in rows]


@router.post("", response_model=RunPublic, status_code=201)
def start_run(
    body: RunCreate, user: CurrentUser, db: SessionDep, clinical: ClinicalDep, engine: EngineDep, now: NowDep
) -> RunPublic:
    """Start a scheduled session on this station's engine (the engine must be idle or armed).

    A session starts at most ``early_start_min`` (a setting, 15 min by default) before its booked time:
    earlier answers 409. It may start late (a patient who comes late still has their session).

    While it runs, a supervising client must send ``POST /api/engine/heartbeat`` (or ``{"type":
    "heartbeat"}`` on ``WS /api/live``) at least every ``heartbeat_timeout_s`` (2 s by default): without it
    the run stops (WDG-4). No session starts while the station cannot record (storage trouble: 503)."""
    scheduled = get_scheduled(db, user, body.scheduled_session_id)
    if engine is None:
        raise Conflict("station", "no engine runs in this server")
    if scheduled.station != clinical.station:
        raise Conflict(
            "station",
            f"the session is scheduled on station {scheduled.station!r}; "
            f"this server is station {clinical.station!r}",
        )
    require_recording(clinical, "a session")
    early_min = float(getattr(clinical.settings, "early_start_min", EARLY_START_MIN))
    earliest = scheduled.starts_at - dt.timedelta(minutes=early_min)
    if now < earliest:
        raise Conflict(
            "scheduled_session_id",
            f"this session is booked for {scheduled.starts_at:%Y-%m-%d %H:%M} UTC and may start from "
            f"{earliest:%H:%M} UTC (at most {early_min:g} min early)",
        )
    require_engine_free(engine)
    version = db.get(PlanVersion, scheduled.plan_version_id)
    patient = db.get(Patient, scheduled.patient_id)
    assert version is not None and patient is not None
    sequence = build_sequence(version.blocks)
    from backend.engine.commands import LoadPlan, Start

    limits = patient_limits(patient)
    from backend.engine.host import WeightsDoNotFit

    stored = data.last_cmac_weights(db, patient.id)
    run = data.start_run(db, user, scheduled, now=now)
    controller = _calibrated_controller(db, user.id, run, now)
    db.commit()  # the run exists (status running) before the engine sees it: a crash now leaves "interrupted"
    try:
        weights = weights_from_bytes(stored)
    except ValueError as exc:
        weights = None
        _weights_not_used(db, user.id, run.id, str(exc), now)
    try:
        try:
            engine.submit(LoadPlan(str(run.id), sequence, limits, controller, weights))
        except WeightsDoNotFit as exc:
            # learned under another controller (a software update that changed the CMAC's grid) or
            # unreadable: they cannot seed this one, and that must not refuse the session. It starts
            # without learned feedforward, and the audit log says why.
            _weights_not_used(db, user.id, run.id, str(exc), now)
            engine.submit(LoadPlan(str(run.id), sequence, limits, controller))
        engine.submit(Start())
    except Exception as exc:  # noqa: BLE001 - refused by the engine: record it, answer 409
        refused = refused_by_engine(db, run, user.id, exc)
        db.commit()
        raise refused from None
    return run_public(run, engine)


def require_recording(clinical: Any, what: str) -> None:
    """503 while the station cannot record (storage trouble): ``what`` would not be recorded."""
    storage = storage_health(clinical)
    if not storage.ok:
        raise HTTPException(503, detail=f"the station cannot record {what} now: {storage.error}")


def require_engine_free(engine: Any) -> None:
    """409 unless the engine is idle or armed: a run starts only on a free engine."""
    state = engine.progress().state
    if state not in ("idle", "armed"):
        raise Conflict("station", f"the engine is {state}: stop or re-arm it first")


def patient_limits(patient: Patient) -> Any:
    """The engine's limits (``backend.engine.commands.PatientLimits``) from the patient's record."""
    from backend.engine.commands import PatientLimits

    return PatientLimits(
        patient.theta_min_deg, patient.theta_max_deg, patient.speed_limit_deg_s, patient.p_max_bar
    )


def refused_by_engine(
    db: Session, run: SessionRun, actor_id: int, exc: Exception, what: str = "run"
) -> Conflict:
    """A run the engine would not take, recorded as aborted (the caller commits), and the 409 to answer."""
    data.finish_run(
        db, run, status="aborted", fault_record={"cause": f"engine refused the run: {exc}"}, actor_id=actor_id
    )
    return Conflict("station", f"the engine refused the {what}: {exc}")


def _calibrated_controller(db: Session, actor_id: int, run: SessionRun, now: Any) -> Any:
    """The controller of the patient's newest usable calibration (noted on the run), or None: the shipped
    controller (no calibration yet, or one whose stored estimates cannot be read: audited)."""
    from control_core.calibration import Calibration

    row = calibrations.latest(db, run.patient_id, usable_only=True)
    if row is None:
        return None
    try:
        controller = Calibration.from_dict(dict(row.estimates)).controller()
    except (TypeError, ValueError) as exc:
        audit.record(
            db,
            actor_id=actor_id,
            action="run.calibration_not_used",
            entity="session_run",
            entity_id=run.id,
            new={"calibration_id": row.id, "reason": str(exc)[:300]},
            at=now,
        )
        return None
    calibrations.used_calibration(run, row)
    return controller


def _weights_not_used(db: Session, actor_id: int, run_id: int, reason: str, now: Any) -> None:
    audit.record(
        db,
        actor_id=actor_id,
        action="run.cmac_weights_not_used",
        entity="session_run",
        entity_id=run_id,
        new={"reason": reason[:300]},
        at=now,
    )
    db.commit()


@router.get("/{run_id}", response_model=RunPublic)
async def get_run(run_id: RunId, user: CurrentUser, clinical: ClinicalDep, engine: EngineDep) -> Response:
    def build(db: Session) -> Entry:
        run = data.get_run(db, user, run_id)
        public = run_public(run)  # without the engine's live state, which the entry must not keep
        return Entry(RUN_JSON.dump_json(public), public if run.status == "running" else None)

    entry = clinical.read_cache.read(("run", run_id, scope(user)), build, shows_telemetry=True)  # samples
    if entry.model is None:
        return entry.response()
    # a running run: the engine's live state as of this request, beside the stored record
    live = _live(engine, entry.model)
    return (
        entry.response()
        if live is None
        else json_response(RUN_JSON.dump_json(entry.model.model_copy(update={"live": live})))
    )


@router.post("/{run_id}/stop", response_model=RunPublic, status_code=202)
def stop_run(
    run_id: RunId, body: RunStop, user: CurrentUser, db: SessionDep, engine: EngineDep, now: NowDep
) -> RunPublic:
    """Ask the engine to stop this run (it vents and ends it as ``stopped``); audited (LOG-2)."""
    run = data.get_run(db, user, run_id)
    if run.status != "running":
        raise Conflict("run_id", f"session run {run_id} is {run.status}, not running")
    if engine is None or _live(engine, run) is None:
        raise Conflict("run_id", f"session run {run_id} is not running on this station's engine")
    from backend.engine.commands import Stop

    engine.submit(Stop(body.reason))
    audit.record(
        db,
        actor_id=user.id,
        action="run.stop",
        entity="session_run",
        entity_id=run.id,
        new={"reason": body.reason},
        at=now,
    )
    db.commit()
    return run_public(run, engine)


@router.get("/{run_id}/metrics", response_model=list[BlockMetricPublic])
def run_metrics(run_id: RunId, user: CurrentUser, db: SessionDep) -> list[BlockMetric]:
    return data.block_metrics(db, data.get_run(db, user, run_id).id)


def _code_names(codes: np.ndarray, names: tuple[str, ...]) -> list[str]:
    """The name of each integer code (``""`` for a code outside ``names``)."""
    return [names[int(c)] if 0 <= c < len(names) else "" for c in codes]


def _flag_names(flags: np.ndarray, names: tuple[str, ...]) -> list[str]:
    """Each flags word as the names of its set bits joined by ``+`` (bit i is ``names[i]``)."""
    words = np.nan_to_num(flags, nan=0.0).astype(np.int64)
    table: dict[int, str] = {}
    out = []
    for w in words.tolist():
        if w not in table:
            table[w] = "+".join(name for i, name in enumerate(names) if w >> i & 1)
        out.append(table[w])
    return out


def csv_columns(ch: dict[str, np.ndarray]) -> tuple[list[str], list[list[str]]]:
    """The CSV's header and its columns as text: every channel (``%.9g``), and after ``state`` and ``flags``
    their names (``state_name``, ``flag_names``) from the engine's layout."""
    from backend.engine.layout import FLAG_NAMES, STATE_NAMES

    names: list[str] = []
    cols: list[list[str]] = []
    for k, v in ch.items():
        names.append(k)
        cols.append([f"{x:.9g}" for x in v.tolist()])
        if k == "state":
            names.append("state_name")
            cols.append(_code_names(v, STATE_NAMES))
        elif k == "flags":
            names.append("flag_names")
            cols.append(_flag_names(v, FLAG_NAMES))
    return names, cols


@router.get(
    "/{run_id}/telemetry.csv",
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "the run's telemetry, one row per sample",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        }
    },
)
def telemetry_csv(
    run_id: RunId,
    user: CurrentUser,
    db: SessionDep,
    clinical: ClinicalDep,
    every: Annotated[int, Query(ge=1, le=10_000, description="keep every n-th sample")] = 1,
) -> StreamingResponse:
    """Full-rate telemetry as CSV: one column per channel (decoded precision as documented in docs/data.md);
    the integer codes are named beside them: ``state_name`` after ``state``, ``flag_names`` after
    ``flags`` (the set bits' names joined by ``+``)."""
    run = data.get_run(db, user, run_id)
    ids = list(
        db.scalars(
            select(TelemetryChunkRow.id)
            .where(TelemetryChunkRow.run_id == run.id, TelemetryChunkRow.seq >= 0)
            .order_by(TelemetryChunkRow.seq)
        )
    )
    if not ids and run.status == "scheduled":
        raise HTTPException(404, detail=f"session run {run_id} has no telemetry")

    def rows() -> Iterator[bytes]:
        header_done, offset = False, 0
        for start in range(0, max(len(ids), 1), 50):
            with clinical.db.read_session() as s:
                blobs = list(
                    s.scalars(
                        select(TelemetryChunkRow.data)
                        .where(TelemetryChunkRow.id.in_(ids[start : start + 50]))
                        .order_by(TelemetryChunkRow.seq)
                    )
                )
            for blob in blobs:
                ch = decode_chunk(blob)
                n = len(next(iter(ch.values()))) if ch else 0
                keep = np.arange((-offset) % every, n, every)
                offset += n
                names, cols = csv_columns({k: v[keep] for k, v in ch.items()})
                buf = io.StringIO()
                w = csv.writer(buf, lineterminator="\n")
                if not header_done:
                    w.writerow(names)
                    header_done = True
                for i in range(keep.size):
                    w.writerow([c[i] for c in cols])
                yield buf.getvalue().encode()
        if not header_done:
            yield b""

    headers = {"Content-Disposition": f'attachment; filename="run-{run.id}-telemetry.csv"'}
    return StreamingResponse(rows(), media_type="text/csv", headers=headers)
