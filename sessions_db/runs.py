"""Session runs: a scheduled session executed on the engine, its outcome, metrics and telemetry."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from sqlalchemy import bindparam, delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Conflict, NotFound
from sessions_db.models import (
    FINAL_RUN_STATUSES,
    BlockMetric,
    Clinician,
    Patient,
    SafetyEvent,
    ScheduledSession,
    SessionRun,
    TelemetryChunkRow,
    utcnow,
)
from sessions_db.patients import visible
from sessions_db.telemetry import ENCODING, concat, decode_chunk, encode_chunk

SUMMARY_FIELDS = (
    "range_min_deg",
    "range_max_deg",
    "rmse_deg",
    "steady_state_error_deg",
    "assistance_share",
    "peak_pressure_bar",
)


_RUN = select(SessionRun).where(SessionRun.id == bindparam("rid"))  # hot path: built once
_RUN_OWN = (
    select(SessionRun)
    .join(Patient, SessionRun.patient_id == Patient.id)
    .where(SessionRun.id == bindparam("rid"), Patient.clinician_id == bindparam("cid"))
)


def get_run(session: Session, actor: Clinician, run_id: int) -> SessionRun:
    q = _RUN if actor.role == "admin" else _RUN_OWN
    run = session.scalar(q, {"rid": run_id, "cid": actor.id})
    if run is None:
        raise NotFound("run_id", f"session run {run_id} not found")
    return run


def list_runs(
    session: Session, actor: Clinician, *, patient_id: int | None = None, limit: int = 500, offset: int = 0
) -> list[SessionRun]:
    pids = visible(actor).with_only_columns(Patient.id)
    q = select(SessionRun).where(SessionRun.patient_id.in_(pids))
    if patient_id is not None:
        q = q.where(SessionRun.patient_id == patient_id)
    return list(session.scalars(q.order_by(SessionRun.id.desc()).offset(offset).limit(limit)))


def running_on(session: Session, station: str) -> SessionRun | None:
    return session.scalar(
        select(SessionRun).where(SessionRun.station == station, SessionRun.status == "running")
    )


def start_unplanned_run(
    session: Session,
    actor: Clinician,
    patient: Patient,
    station: str,
    kind: str,
    *,
    note: dict[str, Any] | None = None,
    audited: dict[str, Any] | None = None,
    now: dt.datetime | None = None,
) -> SessionRun:
    """Record that a run of ``kind`` without a plan or booking (a calibration, an assessment) of
    ``patient`` starts now on ``station`` (status ``running``); ``note``: its ``calibration_note`` from the
    start; ``audited``: what the audit row adds to the kind, the patient and the status."""
    busy = running_on(session, station)
    if busy is not None:
        raise Conflict("station", f"station {station!r} is running session run {busy.id}")
    now = now or utcnow()
    run = SessionRun(
        scheduled_session_id=None,
        patient_id=patient.id,
        plan_version_id=None,
        kind=kind,
        station=station,
        status="running",
        started_at=now,
        started_by=actor.id,
        samples=0,
    )
    if note is not None:  # no note stays SQL NULL (None given to a JSON column would store JSON null)
        run.calibration_note = dict(note)
    try:
        with session.begin_nested():
            session.add(run)
            session.flush()
    except IntegrityError:  # another server on this database started a run on the station meanwhile
        raise Conflict("station", f"station {station!r} is running another session run") from None
    audit.record(
        session,
        actor_id=actor.id,
        action="run.start",
        entity="session_run",
        entity_id=run.id,
        new={"kind": kind, **(audited or {}), "patient_id": patient.id, "status": "running"},
        at=now,
    )
    return run


#: the longest reason stored with a calibration or an assessment, or with a run that gave none [characters]
RESULT_REASON_MAX = 300


def check_storable(session: Session, run: SessionRun, kind: str, result: Any) -> None:
    """Refuse to store a result (a row of the model ``result``) of ``run`` unless ``run`` is a completed
    run of ``kind`` that has none stored yet."""
    article = "an" if kind[0] in "aeiou" else "a"
    if run.kind != kind:
        raise Conflict("run_id", f"run {run.id} is a {run.kind} run, not {article} {kind} run")
    if run.status != "completed":
        raise Conflict("run_id", f"{kind} run {run.id} is {run.status}, not completed")
    if session.scalar(select(result.id).where(result.run_id == run.id)) is not None:
        raise Conflict("run_id", f"{kind} run {run.id} has already been stored")


def record_not_stored(
    session: Session, run: SessionRun, kind: str, reason: str, *, now: dt.datetime | None = None
) -> None:
    """Record on ``run`` (a run of ``kind``) that it gave no result, and why: in its note and the audit."""
    why = reason[:RESULT_REASON_MAX]
    run.calibration_note = {**(run.calibration_note or {}), "stored": False, "reason": why}
    audit.record(
        session,
        actor_id=run.started_by,
        action=f"{kind}.not_stored",
        entity="session_run",
        entity_id=run.id,
        new={"reason": why},
        at=now or utcnow(),
    )


def start_run(
    session: Session, actor: Clinician | None, scheduled: ScheduledSession, *, now: dt.datetime | None = None
) -> SessionRun:
    """Record that ``scheduled`` starts now (status ``running``); the caller then hands it to the engine."""
    if scheduled.status != "scheduled":
        raise Conflict("scheduled_session_id", f"scheduled session {scheduled.id} is {scheduled.status}")
    busy = running_on(session, scheduled.station)
    if busy is not None:
        raise Conflict("station", f"station {scheduled.station!r} is running session run {busy.id}")
    now = now or utcnow()
    scheduled.status = "started"
    run = SessionRun(
        scheduled_session_id=scheduled.id,
        patient_id=scheduled.patient_id,
        plan_version_id=scheduled.plan_version_id,
        station=scheduled.station,
        status="running",
        started_at=now,
        started_by=actor.id if actor else None,
        samples=0,
    )
    try:
        with session.begin_nested():  # a savepoint: a refused insert leaves the transaction usable
            session.add(run)
            session.flush()
    except IntegrityError:
        # another server on this database started a run on the station between the check and the insert
        # (the partial unique index of migration 0003_engine)
        scheduled.status = "scheduled"
        raise Conflict("station", f"station {scheduled.station!r} is running another session run") from None
    audit.record(
        session,
        actor_id=actor.id if actor else None,
        action="run.start",
        entity="session_run",
        entity_id=run.id,
        new={"scheduled_session_id": scheduled.id, "status": "running"},
        at=now,
    )
    return run


def finish_run(
    session: Session,
    run: SessionRun,
    *,
    status: str,
    ended_at: dt.datetime | None = None,
    timing_summary: dict[str, Any] | None = None,
    cmac_weights: bytes | None = None,
    fault_record: dict[str, Any] | None = None,
    actor_id: int | None = None,
) -> SessionRun:
    if status not in FINAL_RUN_STATUSES:
        raise ValueError(f"status={status!r} is not a final run status")
    if run.status != "running":
        raise Conflict("status", f"session run {run.id} is already {run.status}")
    run.status = status
    run.ended_at = ended_at or utcnow()
    run.timing_summary = timing_summary
    run.cmac_weights = cmac_weights
    run.fault_record = fault_record
    audit.record(
        session,
        actor_id=actor_id,
        action="run.end",
        entity="session_run",
        entity_id=run.id,
        old={"status": "running"},
        new={"status": status},
        at=run.ended_at,
    )
    return run


def mark_interrupted(
    session: Session, station: str | None = None, now: dt.datetime | None = None
) -> list[int]:
    """At start-up: runs left ``running`` by a crash become ``interrupted`` (their metrics follow); a run
    ends when its data ends (its last stored sample), not at the restart."""
    q = select(SessionRun).where(SessionRun.status == "running")
    if station is not None:
        q = q.where(SessionRun.station == station)
    ids = []
    for run in session.scalars(q).all():
        finish_run(
            session,
            run,
            status="interrupted",
            ended_at=data_end(session, run) or run.started_at or now or utcnow(),
            fault_record={"cause": "server restarted while the run was active"},
        )
        ids.append(run.id)
    return ids


def last_cmac_weights(session: Session, patient_id: int) -> bytes | None:
    return session.scalar(
        select(SessionRun.cmac_weights)
        .where(
            SessionRun.patient_id == patient_id,
            SessionRun.kind == "therapy",  # a calibration learns nothing
            SessionRun.cmac_weights.is_not(None),
        )
        .order_by(SessionRun.id.desc())
        .limit(1)
    )


# -- telemetry -----------------------------------------------------------------------------------------


def add_telemetry(session: Session, run_id: int, seq: int, t0_s: float, channels: dict[str, Any]) -> int:
    data, n = encode_chunk(channels)
    session.add(
        TelemetryChunkRow(run_id=run_id, seq=seq, t0_s=t0_s, n_samples=n, encoding=ENCODING, data=data)
    )
    session.execute(update(SessionRun).where(SessionRun.id == run_id).values(samples=SessionRun.samples + n))
    return len(data)


def last_sample_t_s(session: Session, run_id: int) -> float | None:
    """The run time of the run's last stored sample [s] (None: nothing stored)."""
    row = session.scalars(
        select(TelemetryChunkRow)
        .where(TelemetryChunkRow.run_id == run_id, TelemetryChunkRow.seq >= 0)
        .order_by(TelemetryChunkRow.seq.desc())
        .limit(1)
    ).first()
    if row is None:
        return None
    t = decode_chunk(row.data).get("t_s")
    return float(t[-1]) if t is not None and len(t) else float(row.t0_s)


def data_end(session: Session, run: SessionRun) -> dt.datetime | None:
    """When the run's stored data ends: its start plus its last sample's run time (None: no data)."""
    t = last_sample_t_s(session, run.id)
    if t is None or run.started_at is None or not math.isfinite(t) or not 0 <= t < 10 * 86_400:
        return None
    return run.started_at + dt.timedelta(seconds=t)


def next_seq(session: Session, run_id: int) -> int:
    last = session.scalar(select(func.max(TelemetryChunkRow.seq)).where(TelemetryChunkRow.run_id == run_id))
    return 0 if last is None else int(last) + 1


def load_telemetry(session: Session, run_id: int) -> dict[str, Any]:
    rows = session.scalars(
        select(TelemetryChunkRow.data)
        .where(TelemetryChunkRow.run_id == run_id, TelemetryChunkRow.seq >= 0)
        .order_by(TelemetryChunkRow.seq)
    )
    return concat([decode_chunk(r) for r in rows])


# -- metrics -------------------------------------------------------------------------------------------


def store_metrics(
    session: Session, run: SessionRun, blocks: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    session.execute(delete(BlockMetric).where(BlockMetric.run_id == run.id))
    for m in blocks:
        session.add(BlockMetric(run_id=run.id, **m))
    for k in SUMMARY_FIELDS:
        setattr(run, k, summary.get(k))


def block_metrics(session: Session, run_id: int) -> list[BlockMetric]:
    return list(
        session.scalars(
            select(BlockMetric)
            .where(BlockMetric.run_id == run_id)
            .order_by(BlockMetric.block_index, BlockMetric.repetition.nulls_first())
        )
    )


# -- safety events -------------------------------------------------------------------------------------


def add_safety_event(
    session: Session,
    *,
    station: str,
    kind: str,
    priority: str,
    cause_code: str,
    message: str = "",
    run_id: int | None = None,
    patient_id: int | None = None,
    at: dt.datetime | None = None,
) -> SafetyEvent:
    ev = SafetyEvent(
        run_id=run_id,
        patient_id=patient_id,
        station=station,
        at=at or utcnow(),
        kind=kind,
        priority=priority,
        cause_code=cause_code[:64],
        message=message[:500],
    )
    session.add(ev)
    session.flush()
    audit.record(
        session,
        actor_id=None,
        action=f"safety.{kind}",
        entity="safety_event",
        entity_id=ev.id,
        new={"run_id": run_id, "cause_code": ev.cause_code, "priority": priority},
        at=ev.at,
    )
    return ev


def acknowledge_event(
    session: Session, actor: Clinician, ev: SafetyEvent, now: dt.datetime | None = None
) -> None:
    if ev.acknowledged_at is not None:
        raise Conflict("event_id", f"safety event {ev.id} is already acknowledged")
    ev.acknowledged_at = now or utcnow()
    ev.acknowledged_by = actor.id
    audit.record(
        session,
        actor_id=actor.id,
        action="alarm.acknowledge",
        entity="safety_event",
        entity_id=ev.id,
        old={"acknowledged": False},
        new={"acknowledged": True},
    )
