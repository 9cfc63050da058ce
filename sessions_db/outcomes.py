"""What happens when a run ends (engine outcome) or is found interrupted at start-up.

Both paths compute the metrics from the telemetry that was saved, store them with the run summary, record
a safety event when the run was stopped by safety or aborted, and (completed runs) evaluate the plan's
progression rule. Each caller runs this in one short write transaction.

One safety trip is one safety event. The engine reports a trip that ends a run twice: the run's outcome
(``stopped_by_safety``, or ``aborted`` by a trip while armed) carries the trip's alarm
(``SessionOutcome.alarm``), and the same alarm goes to the alarm listeners (ALM-1). The telemetry writer
hands both to this module with a :class:`TripEvents` ledger: whichever arrives first stores the event,
the other finds it there and completes it instead of adding a second one. The event keeps the alarm's
UTC time, priority, cause code, safety ID and message and names the run, whose ``fault_record`` and
post-mortem telemetry (``seq = -1``) hold the loop data of the trip.
"""

from __future__ import annotations

import datetime as dt
import io
import math
from collections import OrderedDict
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from sessions_db import audit, runs
from sessions_db.models import Patient, Plan, PlanVersion, SafetyEvent, SessionRun, TelemetryChunkRow, utcnow
from sessions_db.plans import build_sequence
from sessions_db.session_metrics import compute
from sessions_db.telemetry import ENCODING, encode_chunk

ENERGISED_STATES = (2.0, 3.0)  # telemetry ``state``: running, paused (backend.engine.layout.STATE_NAMES)
POST_MORTEM_SEQ = -1  # the fault record's last seconds of loop data (FLT-3)
#: Run outcomes that store a safety event (with the trip's alarm when a trip caused them).
EVENT_STATUSES = ("stopped_by_safety", "aborted")


class TripEvents:
    """Which safety event holds each engine alarm, so that a trip reported both as the alarm and in the
    run's outcome is stored once. Bounded (the newest ``maxlen`` alarms); one per telemetry writer, i.e.
    per engine, whose alarm ids are unique (the key adds the UTC time and the code all the same)."""

    def __init__(self, maxlen: int = 1024) -> None:
        self.maxlen = maxlen
        self._events: OrderedDict[tuple[str, str, str], int] = OrderedDict()

    @staticmethod
    def key(alarm: Any) -> tuple[str, str, str]:
        return (
            str(getattr(alarm, "id", "")),
            str(getattr(alarm, "utc", "")),
            str(getattr(alarm, "code", "")),
        )

    def get(self, alarm: Any) -> int | None:
        return self._events.get(self.key(alarm))

    def put(self, alarm: Any, event_id: int) -> None:
        self._events[self.key(alarm)] = event_id
        while len(self._events) > self.maxlen:
            self._events.popitem(last=False)


def _event_of(session: Session, trips: TripEvents | None, alarm: Any) -> SafetyEvent | None:
    """The stored event of ``alarm`` (the ledger's entry, checked against the row: a rolled-back
    transaction leaves an entry whose row does not exist, or whose id a later row took)."""
    if trips is None or alarm is None:
        return None
    event_id = trips.get(alarm)
    ev = session.get(SafetyEvent, event_id) if event_id is not None else None
    if ev is None or ev.cause_code != str(alarm.code)[:64] or ev.message != _alarm_message(alarm)[:500]:
        return None
    return ev


def _utc(value: Any) -> dt.datetime | None:
    """An ISO 8601 time from the engine (``...Z`` or ``+00:00``) as an aware datetime; None if unreadable."""
    if not value:
        return None
    try:
        at = dt.datetime.fromisoformat(str(value).replace("Z", "+00:00"))
    except ValueError:
        return None
    return at if at.tzinfo else at.replace(tzinfo=dt.UTC)


def _alarm_message(alarm: Any) -> str:
    return f"{getattr(alarm, 'safety_id', '') or ''} {getattr(alarm, 'message', '') or ''}".strip()


def weights_to_bytes(w: Any) -> bytes | None:
    if w is None:
        return None
    buf = io.BytesIO()
    np.save(buf, np.asarray(w), allow_pickle=False)
    return buf.getvalue()


def weights_from_bytes(b: bytes | None) -> np.ndarray | None:
    """Stored weights back as an array; ``ValueError`` when the bytes are not a saved array."""
    if not b:
        return None
    try:
        return np.load(io.BytesIO(b), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"stored CMAC weights are not a saved array ({exc})") from None


def jsonable(x: Any) -> Any:
    """JSON-safe copy (non-finite floats -> None, numpy scalars -> Python, arrays dropped)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fault_dict(fr: Any) -> dict[str, Any] | None:
    if fr is None:
        return None
    if isinstance(fr, dict):
        return jsonable(fr)
    keys = ("cause", "safety_id", "value", "t_s", "utc", "periods_to_vent")
    return jsonable({k: getattr(fr, k, None) for k in keys})


def compute_and_store_metrics(session: Session, run: SessionRun) -> dict[str, Any]:
    """Compute and store the run's metrics from its stored telemetry; that telemetry."""
    v = session.get(PlanVersion, run.plan_version_id) if run.plan_version_id is not None else None
    patient = session.get(Patient, run.patient_id)
    assert patient is not None
    tel = runs.load_telemetry(session, run.id)
    try:
        seq = build_sequence(v.blocks) if v is not None else None  # a calibration run plays no plan
    except ValueError:
        seq = None
    blocks, summary = compute(tel, seq, patient.p_max_bar)
    runs.store_metrics(session, run, blocks, summary)
    return tel


def _periods(timing: dict[str, Any]) -> int | None:
    """The loop's count of the run's energised (running or paused) periods, one telemetry row each."""
    n = timing.get("periods")
    if (
        isinstance(n, bool)
        or not isinstance(n, int | float | np.integer | np.floating)
        or not math.isfinite(n)
    ):
        return None
    return int(n) if 0 <= n < 2**31 else None


def _account(run: SessionRun, tel: dict[str, Any], timing: dict[str, Any]) -> None:
    """The run's expected samples and end time, from the loop's count and the stored telemetry.

    The loop records one row per energised period (``timing_summary.periods``) and a few rows around
    them (armed, stopping), all stored with the run: expected = those periods + the stored rows that are
    not energised, so ``samples_lost`` is the energised rows that never reached the database. The run
    ended when the later of its periods and its stored data ends (the outcome itself may be stored late:
    after a backlog of telemetry, or once storage works again)."""
    t = np.asarray(tel.get("t_s", ()), float)
    state = np.asarray(tel.get("state", ()), float)
    periods = _periods(timing)
    if periods is not None:
        around = int(state.size - np.isin(state, ENERGISED_STATES).sum()) if state.size == t.size else 0
        run.samples_expected = periods + around
    ends = []
    rate = timing.get("rate_hz")
    if run.started_at is not None:
        if periods is not None and isinstance(rate, int | float) and rate > 0:
            ends.append(run.started_at + dt.timedelta(seconds=periods / float(rate)))
        if t.size and math.isfinite(t[-1]) and 0 <= t[-1] < 10 * 86_400:
            ends.append(run.started_at + dt.timedelta(seconds=float(t[-1])))
    if ends:
        run.ended_at = max(ends)


def apply_outcome(
    session: Session, outcome: Any, *, station: str, trips: TripEvents | None = None
) -> SessionRun | None:
    """Store an engine ``SessionOutcome`` for the run it names; None if that run is unknown here.

    ``trips``: the writer's ledger of alarms already stored (the trip's alarm may have come first)."""
    try:
        run_id = int(outcome.run_id)
    except (TypeError, ValueError):
        return None
    run = session.get(SessionRun, run_id)
    if run is None or run.status != "running":
        return None
    fr = getattr(outcome, "fault_record", None)
    timing = dict(outcome.timing_summary or {})
    runs.finish_run(
        session,
        run,
        status=outcome.status,
        ended_at=utcnow(),  # until the data below says when it ended
        timing_summary=jsonable(timing),
        cmac_weights=weights_to_bytes(getattr(outcome, "cmac_weights", None)),
        fault_record=_fault_dict(fr),
    )
    channels = getattr(fr, "channels", None)
    if channels:
        data, n = encode_chunk({k: np.asarray(v) for k, v in channels.items()})
        session.add(
            TelemetryChunkRow(
                run_id=run.id,
                seq=POST_MORTEM_SEQ,
                t0_s=float(getattr(fr, "t_s", 0.0) or 0.0),
                n_samples=n,
                encoding=ENCODING,
                data=data,
            )
        )
    session.flush()
    tel = compute_and_store_metrics(session, run)
    _account(run, tel, timing)
    if outcome.status in EVENT_STATUSES:
        _store_run_event(session, run, outcome, station=station, trips=trips)
    if outcome.status == "completed":
        from sessions_db.progression import evaluate

        plan_id = v_plan_id(session, run)
        plan = session.get(Plan, plan_id) if plan_id is not None else None
        if plan is not None:
            evaluate(session, plan)
    return run


def _store_run_event(
    session: Session, run: SessionRun, outcome: Any, *, station: str, trips: TripEvents | None
) -> SafetyEvent:
    """The safety event of a run that ended by safety or was aborted: one per trip (module docstring)."""
    alarm = getattr(outcome, "alarm", None)
    fd = run.fault_record or {}
    ev = _event_of(session, trips, alarm)
    if ev is not None:  # the alarm came first: this is its trip; name the run and how it ended
        old = {"kind": ev.kind, "run_id": ev.run_id}
        ev.kind, ev.run_id, ev.patient_id = outcome.status, run.id, run.patient_id
        audit.record(
            session,
            actor_id=None,
            action=f"safety.{outcome.status}",
            entity="safety_event",
            entity_id=ev.id,
            old=old,
            new={"kind": ev.kind, "run_id": run.id},
        )
        return ev
    if alarm is not None:
        cause = str(getattr(alarm, "code", "") or fd.get("cause") or outcome.status)
        priority = str(getattr(alarm, "priority", "") or "high")[:8]
        message = _alarm_message(alarm)
        at = _utc(getattr(alarm, "utc", None))
    else:  # an outcome without an alarm: an abort (plan replaced, stopped while armed), or an older engine
        cause = str(fd.get("cause") or outcome.status)
        priority = "high"
        message = f"{fd.get('safety_id') or ''} {fd.get('cause') or ''}".strip()
        at = _utc(fd.get("utc"))
    ev = runs.add_safety_event(
        session,
        station=station,
        kind=outcome.status,
        priority=priority,
        cause_code=cause,
        message=message,
        run_id=run.id,
        patient_id=run.patient_id,
        at=at,
    )
    if trips is not None and alarm is not None:
        trips.put(alarm, ev.id)
    return ev


def v_plan_id(session: Session, run: SessionRun) -> int | None:
    if run.plan_version_id is None:
        return None
    v = session.get(PlanVersion, run.plan_version_id)
    return v.plan_id if v else None


def recover_interrupted(session: Session, station: str | None) -> list[int]:
    """Start-up: runs a crash left ``running`` become ``interrupted``, with metrics from the saved telemetry."""
    ids = runs.mark_interrupted(session, station)
    for run_id in ids:
        run = session.get(SessionRun, run_id)
        assert run is not None
        compute_and_store_metrics(session, run)
        runs.add_safety_event(
            session,
            station=run.station,
            kind="interrupted",
            priority="medium",
            cause_code="server_restart",
            message="the server stopped while the run was active",
            run_id=run.id,
            patient_id=run.patient_id,
        )
    return ids


def _during(run: SessionRun, at: dt.datetime) -> bool:
    """Whether an alarm at ``at`` belongs to ``run``: the run is active, or it ended no earlier. The
    engine names its last run in the alarms it raises while idle afterwards (an e-stop pressed between
    sessions): those are the station's events, not that patient's."""
    if run.status == "running":
        return True
    return (
        run.ended_at is not None and (run.started_at is None or run.started_at <= at) and at <= run.ended_at
    )


def store_alarm(
    session: Session, alarm: Any, *, station: str, trips: TripEvents | None = None
) -> SafetyEvent | None:
    """An engine ``Alarm`` (priority, UTC time, cause code, run) as a safety event (ALM-1); one raised
    while no run of the station is active is a station event (no run, no patient).

    None when ``trips`` shows the alarm already stored, with the outcome of the run its trip ended."""
    if _event_of(session, trips, alarm) is not None:
        return None
    run_id = patient_id = None
    try:
        run = session.get(SessionRun, int(alarm.run_id)) if alarm.run_id is not None else None
    except (TypeError, ValueError):
        run = None
    at = _utc(alarm.utc) or utcnow()
    if run is not None and _during(run, at):
        run_id, patient_id = run.id, run.patient_id
    ev = runs.add_safety_event(
        session,
        station=station,
        kind="alarm",
        priority=str(alarm.priority)[:8],
        cause_code=str(alarm.code),
        message=_alarm_message(alarm),
        run_id=run_id,
        patient_id=patient_id,
        at=at,
    )
    if trips is not None:
        trips.put(alarm, ev.id)
    return ev
